"""``dynamicverse preview`` (contact sheet PNG) and ``dynamicverse export`` (GLB)."""

from __future__ import annotations

import argparse

import numpy as np
import pytest

from dynamicverse.errors import DynamicVerseError
from dynamicverse.schemas import Boxes3D, Frame, Scene, SceneInfo, SceneObject

SCENE = "synthetic-0000"  # 8 frames at 48x64, 2 objects with boxes on every frame (conftest)


def _parser() -> argparse.ArgumentParser:
    from dynamicverse.cli import export, preview

    parser = argparse.ArgumentParser(prog="dynamicverse")
    sub = parser.add_subparsers(dest="command", required=True)
    preview.add_parser(sub)
    export.add_parser(sub)
    return parser


def _run(argv: list[str]) -> int:
    args = _parser().parse_args(argv)
    return args.run(args)


def _load_glb(path):
    import trimesh

    loaded = trimesh.load(str(path), file_type="glb")
    assert isinstance(loaded, trimesh.Scene)
    return loaded


@pytest.fixture(scope="module")
def handle(dataset_dir):
    from dynamicverse import open_dataset

    return open_dataset(dataset_dir).scene(SCENE)


@pytest.fixture(scope="module")
def bare_dataset(tmp_path_factory):
    """One scene with RGB and cameras only (no depth, no masks) and one object with 3D boxes."""
    from dynamicverse import write_dataset

    n, h, w = 5, 12, 16
    boxes = Boxes3D(
        frames=[1, 3], center=[[0.0, 0.5, 3.0], [0.2, 0.5, 3.1]], size=[[1.0, 0.5, 0.25], [1.0, 0.5, 0.25]],
        rotation=[[1.0, 0.0, 0.0, 0.0], [np.cos(0.3), 0.0, np.sin(0.3), 0.0]],
    )
    info = SceneInfo(id="bare", source="toy", num_frames=n, height=h, width=w, fps=10.0, modalities=(),
                     objects=[SceneObject(id=4, category="crate", frames=[1, 3], boxes=boxes)])
    rng = np.random.default_rng(0)

    def frames():
        for i in range(n):
            c2w = np.eye(4)
            c2w[0, 3] = 0.1 * i
            yield Frame(index=i, timestamp=i / 10, rgb=rng.integers(0, 256, (h, w, 3), dtype=np.uint8),
                        K=[[20.0, 0, (w - 1) / 2], [0, 20.0, (h - 1) / 2], [0, 0, 1]], cam2world=c2w)

    out = tmp_path_factory.mktemp("bare")
    write_dataset([Scene(info, frames())], out)
    return out


# -- pure functions --------------------------------------------------------------------------


def test_select_frames():
    from dynamicverse.viz import select_frames

    assert select_frames(8, 4) == [0, 2, 5, 7]
    assert select_frames(8, 1) == [0]
    assert select_frames(3, 10) == [0, 1, 2]
    assert select_frames(5, None) == [0, 1, 2, 3, 4]
    with pytest.raises(DynamicVerseError):
        select_frames(5, 0)


def test_box_corners_and_edges():
    from dynamicverse.viz import BOX_EDGES, box_corners

    q = np.array([np.cos(0.4), 0.0, 0.0, np.sin(0.4)])  # 0.8 rad about z
    corners = box_corners([1.0, 2.0, 3.0], [2.0, 4.0, 6.0], q)
    assert np.allclose(corners.mean(axis=0), [1, 2, 3])
    assert len(BOX_EDGES) == 12 and len(set(BOX_EDGES)) == 12
    lengths = sorted(np.linalg.norm(corners[a] - corners[b]) for a, b in BOX_EDGES)
    assert np.allclose(lengths, [2] * 4 + [4] * 4 + [6] * 4)


def test_colorize_depth_invalid_black_and_near_red():
    from dynamicverse.viz import colorize_depth

    depth = np.array([[0.0, 1.0, 10.0, np.inf]], np.float32)
    rgb = colorize_depth(depth, 1.0, 10.0)
    assert rgb.dtype == np.uint8 and rgb.shape == (1, 4, 3)
    assert (rgb[0, 0] == 0).all() and (rgb[0, 3] == 0).all()
    assert rgb[0, 1, 0] > rgb[0, 1, 2]  # near: red
    assert rgb[0, 2, 2] > rgb[0, 2, 0]  # far: blue


# -- preview ---------------------------------------------------------------------------------


def test_preview_layout_and_panels(dataset_dir, handle, tmp_path, capsys):
    import cv2

    from dynamicverse.viz import object_colour, select_frames, sheet_layout

    out = tmp_path / "sub" / "sheet.png"
    assert _run(["preview", str(dataset_dir), SCENE, "-o", str(out), "--frames", "3"]) == 0
    assert capsys.readouterr().out.strip() == str(out)
    assert not list(out.parent.glob(".*.tmp"))
    bgr = cv2.imread(str(out), cv2.IMREAD_COLOR)
    assert bgr is not None
    sheet = bgr[..., ::-1]

    h, w = handle.info.height, handle.info.width
    layout = sheet_layout(h, w, 3)
    k = int(layout.scale)
    assert k >= 2 and (layout.panel_h, layout.panel_w) == (h * k, w * k)
    assert sheet.shape == (layout.height, layout.width, 3)
    # Header + 3 rows of panels; gutter + 3 columns + a camera-path panel.
    assert layout.height == layout.header_h + 3 * layout.panel_h + 3 * layout.pad
    assert layout.width == layout.gutter_w + 3 * (layout.panel_w + layout.pad) + layout.path_w + layout.pad

    for row, index in enumerate(select_frames(len(handle), 3)):
        frame = handle[index]
        panels = []
        for col in range(3):
            y, x = layout.panel_origin(row, col)
            panels.append(sheet[y : y + layout.panel_h, x : x + layout.panel_w])
        # RGB: nearest-neighbour magnification, every source pixel a k x k block.
        assert np.array_equal(panels[0][::k, ::k], frame.rgb)
        assert np.array_equal(panels[0], np.repeat(np.repeat(frame.rgb, k, 0), k, 1))
        # Depth: black exactly where the depth is invalid (synthetic depth is valid everywhere).
        depth_panel = panels[1][::k, ::k].astype(int)
        assert (depth_panel.sum(-1) > 0).all()
        # Instances: unchanged where id 0, a 50% blend with the object's colour elsewhere.
        overlay = panels[2][::k, ::k].astype(int)
        mask = frame.instance_mask
        assert mask.any()
        assert np.array_equal(overlay[mask == 0], frame.rgb[mask == 0])
        assert (overlay[mask != 0] != frame.rgb[mask != 0]).any(axis=-1).all()
        for obj_id in np.unique(mask[mask != 0]):
            expected = np.round(0.5 * frame.rgb[mask == obj_id] + 0.5 * np.array(object_colour(int(obj_id))))
            assert np.abs(overlay[mask == obj_id] - expected).max() <= 1

    # The camera-path panel has drawing in it (polyline, ticks, highlight colour).
    y, x = layout.path_origin
    path_panel = sheet[y : y + layout.rows_h, x : x + layout.path_w].astype(int)
    assert len(np.unique(path_panel.reshape(-1, 3), axis=0)) > 10
    highlight = (np.abs(path_panel - np.array([255, 170, 0])).sum(-1) < 30).sum()
    assert highlight > 20


def test_preview_default_frames_and_missing_modalities(bare_dataset, tmp_path):
    import cv2

    from dynamicverse.viz import MISSING_GREY, sheet_layout

    out = tmp_path / "bare.png"
    assert _run(["preview", str(bare_dataset), "bare", "-o", str(out)]) == 0
    sheet = cv2.imread(str(out))[..., ::-1]
    layout = sheet_layout(12, 16, 4)  # default --frames 4
    assert sheet.shape == (layout.height, layout.width, 3)
    for col in (1, 2):  # "no depth", "no instance mask": grey panels with a label
        y, x = layout.panel_origin(0, col)
        panel = sheet[y : y + layout.panel_h, x : x + layout.panel_w].reshape(-1, 3)
        grey = (panel == np.array(MISSING_GREY)).all(-1).mean()
        assert 0.7 < grey < 1.0


def test_contact_sheet_function(handle):
    from dynamicverse.viz import contact_sheet, sheet_layout

    sheet = contact_sheet(handle, 2)
    assert sheet.dtype == np.uint8
    layout = sheet_layout(handle.info.height, handle.info.width, 2)
    assert sheet.shape == (layout.height, layout.width, 3)


# -- export ----------------------------------------------------------------------------------


def _world_points(handle, frames):
    import torch

    from dynamicverse.geometry.camera import depth_to_pointmap

    pts, cols = [], []
    for i in frames:
        f = handle[i]
        pm = depth_to_pointmap(torch.tensor(f.depth, dtype=torch.float64), torch.tensor(f.K), torch.tensor(f.cam2world)).numpy()
        ok = np.isfinite(pm).all(-1)
        pts.append(pm[ok])
        cols.append(f.rgb[ok])
    return np.concatenate(pts), np.concatenate(cols)


def test_export_glb_contents(dataset_dir, handle, tmp_path, capsys):
    from scipy.spatial import cKDTree

    from dynamicverse.synthetic import ROOM_HI, ROOM_LO
    from dynamicverse.viz import BOX_EDGES, box_corners, select_frames

    out = tmp_path / "scene.glb"
    assert _run(["export", str(dataset_dir), SCENE, "-o", str(out), "--frames", "4", "--max-points", "3000"]) == 0
    printed = capsys.readouterr().out.strip().splitlines()
    assert printed == [f"{out}: 3000 points, 4 cameras, 8 boxes"]
    assert not list(tmp_path.glob(".*.tmp"))

    chosen = select_frames(len(handle), 4)
    objects = [o for o in handle.info.objects if o.boxes is not None]
    expected_boxes = {f"box_{o.id}_f{f:04d}" for o in objects for f in o.boxes.frames.tolist() if f in chosen}
    assert len(expected_boxes) == 8
    expected = {"points", "trajectory"} | {f"camera_{i:04d}" for i in chosen} | expected_boxes

    scene = _load_glb(out)
    assert set(scene.geometry) == expected
    assert set(scene.graph.nodes_geometry) == expected
    for name in expected:
        transform, geom = scene.graph[name]
        assert geom == name and np.allclose(transform, np.eye(4))

    # Point cloud: world points of depth pixels, coloured by RGB, inside the room.
    cloud = scene.geometry["points"]
    assert type(cloud).__name__ == "PointCloud" and len(cloud.vertices) == 3000
    ref_pts, ref_cols = _world_points(handle, chosen)
    dist, idx = cKDTree(ref_pts).query(cloud.vertices)
    assert dist.max() < 1e-3
    assert np.array_equal(np.asarray(cloud.colors)[:, :3], ref_cols[idx])
    assert (cloud.vertices >= ROOM_LO - 1e-3).all() and (cloud.vertices <= ROOM_HI + 1e-3).all()
    assert len(np.unique(idx)) == 3000  # sampled without replacement

    # Boxes: wireframe vertices are the 8 independently computed corners, 12 edges of them.
    for o in objects:
        for j, f in enumerate(o.boxes.frames.tolist()):
            if f not in chosen:
                continue
            path = scene.geometry[f"box_{o.id}_f{f:04d}"]
            corners = box_corners(o.boxes.center[j], o.boxes.size[j], o.boxes.rotation[j])
            verts = np.asarray(path.vertices)
            d = np.linalg.norm(verts[:, None] - corners[None], axis=-1)
            assert d.min(axis=1).max() < 1e-5  # every vertex is a corner
            assert d.min(axis=0).max() < 1e-5  # every corner is a vertex
            segments = _segments(path)
            assert len(segments) == 12
            edge_set = {tuple(sorted((int(np.argmin(np.linalg.norm(corners - s[0], axis=1))),
                                      int(np.argmin(np.linalg.norm(corners - s[1], axis=1)))))) for s in segments}
            assert edge_set == {tuple(sorted(e)) for e in BOX_EDGES}

    # Cameras: frustum apex at the camera centre, pointing along the camera's +z.
    _, c2w, _ = handle.dataset.camera(np.asarray(handle.dataset.frame_rows(SCENE)))
    for i in chosen:
        segs = _segments(scene.geometry[f"camera_{i:04d}"])
        assert len(segs) == 10
        apex = segs[:4, 0]
        assert np.allclose(apex, c2w[i, :3, 3], atol=1e-5)
        far = segs[:4, 1].mean(axis=0) - c2w[i, :3, 3]
        depth = far @ c2w[i, :3, 2]
        assert depth > 0 and np.allclose(far / np.linalg.norm(far), c2w[i, :3, 2], atol=1e-5)
        extent = np.linalg.norm(ref_pts.max(0) - ref_pts.min(0))
        assert 0.01 * extent < depth < 0.1 * extent


def _segments(path) -> np.ndarray:
    """(n, 2, 3) line segments of a Path3D loaded from GLB.

    The file stores GL_LINES (consecutive vertex pairs are segments); trimesh's loader wraps
    them in one polyline entity, so read the raw vertex pairs.
    """
    verts = np.asarray(path.vertices, dtype=np.float64)
    assert len(verts) % 2 == 0
    return verts.reshape(-1, 2, 3)


def test_export_all_frames_and_deterministic(dataset_dir, handle, tmp_path, capsys):
    from dynamicverse.viz import scene_to_trimesh

    a = tmp_path / "a.glb"
    b = tmp_path / "b.glb"
    for out in (a, b):
        assert _run(["export", str(dataset_dir), SCENE, "-o", str(out), "--max-points", "500"]) == 0
    assert a.read_bytes() == b.read_bytes()
    n = len(handle)
    assert f"500 points, {n} cameras, {2 * n} boxes" in capsys.readouterr().out
    scene = _load_glb(a)
    assert sum(name.startswith("camera_") for name in scene.geometry) == n
    # More frames than the point-cloud cap: the cloud uses only an evenly spaced subset.
    small = scene_to_trimesh(handle, None, 10**9, max_cloud_frames=2)
    assert len(small.geometry["points"].vertices) == 2 * handle.info.height * handle.info.width
    assert small.metadata["dynamicverse"]["cameras"] == n


def test_export_without_depth(bare_dataset, tmp_path, capsys):
    from dynamicverse.viz import box_corners

    out = tmp_path / "bare.glb"
    assert _run(["export", str(bare_dataset), "bare", "-o", str(out)]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 2 and "no depth" in lines[0]
    assert lines[1] == f"{out}: 0 points, 5 cameras, 2 boxes"
    scene = _load_glb(out)
    assert set(scene.geometry) == {"trajectory", "box_4_f0001", "box_4_f0003"} | {f"camera_{i:04d}" for i in range(5)}
    verts = np.asarray(scene.geometry["box_4_f0003"].vertices)
    corners = box_corners([0.2, 0.5, 3.1], [1.0, 0.5, 0.25], [np.cos(0.3), 0.0, np.sin(0.3), 0.0])
    assert np.linalg.norm(verts[:, None] - corners[None], axis=-1).min(axis=1).max() < 1e-5


# -- errors ----------------------------------------------------------------------------------


@pytest.mark.parametrize("command", ["preview", "export"])
def test_unknown_scene(dataset_dir, tmp_path, command):
    out = tmp_path / "x.out"
    with pytest.raises(DynamicVerseError, match="no-such-scene.*no such scene"):
        _run([command, str(dataset_dir), "no-such-scene", "-o", str(out)])
    assert not out.exists()


@pytest.mark.parametrize("command", ["preview", "export"])
def test_cli_main_exit_code(dataset_dir, tmp_path, capsys, monkeypatch, command):
    import dynamicverse.cli as cli

    monkeypatch.setattr(cli, "COMMANDS", ["preview", "export"])
    assert cli.main([command, str(dataset_dir), "no-such-scene", "-o", str(tmp_path / "x")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1
    assert err[0].startswith("error: SchemaError:") and "scene=no-such-scene" in err[0] and SCENE in err[0]
    assert cli.main([command, str(tmp_path / "not-a-dataset"), SCENE, "-o", str(tmp_path / "y")]) == 1
    assert "CatalogError" in capsys.readouterr().err


def test_bad_frames_argument(dataset_dir, tmp_path):
    with pytest.raises(SystemExit):
        _parser().parse_args(["preview", str(dataset_dir), SCENE, "-o", str(tmp_path / "x.png"), "--frames", "0"])
