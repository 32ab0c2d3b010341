"""``dynamicverse eval`` with dynamicverse datasets as predictions and ground truth."""

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dynamicverse import write_dataset
from dynamicverse.cli import main
from dynamicverse.io.formats.tum import write_tum_trajectory
from dynamicverse.schemas import Scene


def _transformed(scene, depth_scale, pose_scale, focal_scale):
    """The scene with depth scaled, camera positions moved by a Sim(3) and focal lengths scaled."""
    G = Rotation.from_euler("xyz", [5, -10, 20], degrees=True).as_matrix()
    frames = []
    for f in scene.frames:
        T = f.cam2world.copy()
        T[:3, :3] = G @ T[:3, :3]
        T[:3, 3] = pose_scale * G @ T[:3, 3] + [0.5, -1.0, 2.0]
        K = f.K.copy()
        K[0, 0] *= focal_scale
        K[1, 1] *= focal_scale
        frames.append(type(f)(**{**f.__dict__, "cam2world": T, "K": K, "depth": f.depth * depth_scale}))
    return Scene(scene.info, frames)


@pytest.fixture(scope="module")
def pred_and_gt(tmp_path_factory, synthetic_scenes):
    root = tmp_path_factory.mktemp("evalds")
    gt = synthetic_scenes[1]
    write_dataset([gt], root / "gt")
    write_dataset([_transformed(gt, 2.0, 3.0, 1.1)], root / "pred")
    write_dataset(synthetic_scenes, root / "many")
    return root, gt


def _run(tmp_path, *argv):
    out = tmp_path / "m.json"
    assert main(["eval", *argv, "--json", str(out)]) == 0
    return json.loads(out.read_text())


def test_datasets_as_prediction_and_ground_truth(pred_and_gt, tmp_path):
    root, _ = pred_and_gt
    pose = _run(tmp_path, "pose", "--pred", str(root / "pred"), "--gt", str(root / "gt"))
    assert pose["ate"] < 1e-6 and pose["rpe_rot"] < 1e-4
    depth = _run(tmp_path, "depth", "--pred", str(root / "pred"), "--gt", str(root / "gt"), "--alignment", "lsq_scale")
    assert depth["abs_rel"] < 2e-4 and depth["delta1"] == 1.0
    focal = _run(tmp_path, "intrinsics", "--pred", str(root / "pred"), "--gt", str(root / "gt"))
    assert focal["rfe"] == pytest.approx(0.1, abs=1e-9)


def test_dataset_against_a_trajectory_file_and_scene_choice(pred_and_gt, tmp_path, capsys):
    root, gt = pred_and_gt
    cam2world = np.stack([f.cam2world for f in gt.frames])
    timestamps = np.array([f.timestamp for f in gt.frames])
    write_tum_trajectory(tmp_path / "traj.txt", timestamps, cam2world)
    pose = _run(tmp_path, "pose", "--pred", str(tmp_path / "traj.txt"), "--gt", str(root / "many"), "--scene", gt.info.id)
    assert pose["ate"] < 1e-6
    assert main(["eval", "pose", "--pred", str(tmp_path / "traj.txt"), "--gt", str(root / "many")]) == 1
    assert "holds 3 scenes; pick one with --scene" in capsys.readouterr().err
