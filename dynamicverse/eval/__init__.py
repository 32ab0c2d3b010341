"""Evaluation: depth, pose and intrinsics metrics with the paper's protocols."""
