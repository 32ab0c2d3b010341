"""The offline moving-object recovery on real frames: a short, downscaled excerpt of DAVIS 2016
``car-shadow`` (one annotated mover, a car), given as plain frames with its annotations
withheld, must give a few objects, not fragments, and one of them must match the car.

The excerpt (12 frames: source frames 0, 2, ..., 22, resized to 384 x 216, JPEG quality 90;
the annotations resized alike) is read from ``tests/data/davis2016_car-shadow_crop`` when that
folder exists (``python tests/test_objects_real_frames.py`` writes it from the shared sample),
else made in a temporary folder from ``../shared/data/davis2016``; the test skips when neither
is there. DAVIS is distributed for research under its own terms: see ../shared/data/README.md
before committing the excerpt.
"""

from __future__ import annotations

import re
import subprocess
import sys
import time
import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest

from dynamicverse.builders.videos import VideosBuilder
from dynamicverse.objects.stage import MotionConfig, ObjectsConfig, ObjectsStage
from dynamicverse.pipeline.artefacts import SceneView
from dynamicverse.pipeline.stages import CurateStage

SEQUENCE = "car-shadow"
SOURCE_FRAMES = range(0, 24, 2)
SIZE = (384, 216)  # width, height
CROP = Path(__file__).resolve().parent / "data" / f"davis2016_{SEQUENCE}_crop"
SHARED = Path(__file__).resolve().parents[2] / "shared" / "data" / "davis2016"


def write_crop(dst: Path, davis: Path = SHARED) -> Path:
    """The excerpt under ``dst``: ``JPEGImages/<sequence>/%05d.jpg`` and ``Annotations/%05d.png``
    (0 / 255), numbered from 0."""
    frames, masks = dst / "JPEGImages" / SEQUENCE, dst / "Annotations"
    frames.mkdir(parents=True)
    masks.mkdir(parents=True)
    for i, t in enumerate(SOURCE_FRAMES):
        image = cv2.imread(str(davis / "JPEGImages" / "480p" / SEQUENCE / f"{t:05d}.jpg"))
        mask = cv2.imread(str(davis / "Annotations" / "480p" / SEQUENCE / f"{t:05d}.png"), cv2.IMREAD_GRAYSCALE)
        cv2.imwrite(str(frames / f"{i:05d}.jpg"), cv2.resize(image, SIZE, interpolation=cv2.INTER_AREA), [cv2.IMWRITE_JPEG_QUALITY, 90])
        cv2.imwrite(str(masks / f"{i:05d}.png"), (cv2.resize(mask, SIZE, interpolation=cv2.INTER_AREA) > 127).astype(np.uint8) * 255)
    return dst


@pytest.fixture(scope="module")
def excerpt(tmp_path_factory) -> Path:
    if CROP.is_dir():
        return CROP
    if not SHARED.is_dir():
        pytest.skip(f"neither {CROP} nor {SHARED} is here")
    return write_crop(tmp_path_factory.mktemp("davis") / "crop")


def _objects(excerpt: Path, offline: str, **motion) -> tuple[dict, np.ndarray]:
    builder = VideosBuilder(excerpt / "JPEGImages")  # plain frames: the videos builder knows no annotations
    scene = builder.load_scene(builder.scene_ids()[0])
    view = SceneView(scene, CurateStage().run(SceneView(scene, {})))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the epipolar masking of "regions" reports its fallbacks
        out = ObjectsStage(ObjectsConfig(offline=offline, motion=MotionConfig(**motion))).run(view)
    truth = np.stack([cv2.imread(str(f), cv2.IMREAD_GRAYSCALE) > 127 for f in sorted((excerpt / "Annotations").glob("*.png"))])
    return out, truth


def _best_iou(instance: np.ndarray, truth: np.ndarray) -> float:
    """Best over objects of the per-frame IoU with the annotation, mean over frames."""
    best = 0.0
    for k in range(1, int(instance.max()) + 1):
        m = instance == k
        best = max(best, float(np.mean((m & truth).sum(axis=(1, 2)) / np.maximum((m | truth).sum(axis=(1, 2)), 1))))
    return best


def test_one_real_mover_gives_one_object_that_matches_it(excerpt):
    start = time.perf_counter()
    out, truth = _objects(excerpt, "motion")
    seconds = time.perf_counter() - start
    instance = out["instance_mask"]
    assert instance.shape == truth.shape == (len(SOURCE_FRAMES), SIZE[1], SIZE[0])
    # measured: 1 object (confidence 1.0), best IoU 0.78 with the appearance refinement (0.52
    # without: the car's shadow moves with it and is not annotated); the full sequence at
    # 854 x 480 gives 1 object, IoU 0.71 (0.68 without)
    assert 1 <= len(out["objects"]) <= 3
    assert all(o["category"] == "unknown" and o["dynamic"] and o["confidence"] >= 0.5 for o in out["objects"])
    assert _best_iou(instance, truth) >= 0.68
    print(f"{len(out['objects'])} objects, best IoU {_best_iou(instance, truth):.3f}, {seconds:.1f} s")


def test_the_appearance_refinement_is_what_delimits_the_car(excerpt):
    """The same frames without the refinement: the same object, its mask the grouping's (the
    shadow and the smoothed residual's blur), so a lower IoU (measured 0.52 against 0.78)."""
    refined, truth = _objects(excerpt, "motion")
    grouped, _ = _objects(excerpt, "motion", refine=False)
    assert len(grouped["objects"]) == len(refined["objects"])
    assert _best_iou(refined["instance_mask"], truth) >= _best_iou(grouped["instance_mask"], truth) + 0.15


def test_the_count_check_catches_fragmenting(excerpt):
    """The version-1 region tracking of the epipolar masks, on the same frames, fragments
    (measured: 23 objects, best IoU 0.19): the bound above is not one any output passes."""
    out, truth = _objects(excerpt, "regions")
    assert len(out["objects"]) > 3 and _best_iou(out["instance_mask"], truth) < 0.5


BENCHMARK = "python benchmarks/objects_real.py --sequences car-shadow --unrefined --no-others --repeat 3"  # docs/annotations.md


def test_the_documented_benchmark_on_the_whole_car_shadow_sequence():
    """The command docs/annotations.md gives, run as written (``python`` being this
    interpreter): the whole 40-frame sequence at 854 x 480, with and without the refinement,
    three times each (median seconds)."""
    if not SHARED.is_dir():
        pytest.skip(f"{SHARED} is not here")
    root = Path(__file__).resolve().parents[1]
    done = subprocess.run([sys.executable, *BENCHMARK.split()[1:]], cwd=root, capture_output=True, text=True, timeout=600, check=True)
    row = next(line for line in done.stdout.splitlines() if line.startswith("| car-shadow |"))
    cells = [c.strip() for c in row.split("|")[1:-1]]
    # sequence, frames, then objects / best IoU / seconds for regions (quoted), unrefined, refined
    assert cells[:2] == ["car-shadow", "40"] and cells[5] == cells[8] == "1", row
    unrefined, refined = float(cells[6]), float(cells[9])
    # measured: 0.675 unrefined, 0.713 refined
    assert refined >= 0.69 and refined >= unrefined + 0.02, row
    assert re.search(r"refined / unrefined seconds: [0-9.]+x", row)


if __name__ == "__main__":
    print(write_crop(CROP))
