"""Builders: one module per source dataset (see docs/builders.md)."""
