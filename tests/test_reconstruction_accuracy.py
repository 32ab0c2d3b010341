"""End-to-end accuracy of dynamic BA on the synthetic suite (offline backends, corrupted prior).

Thresholds were set from measurement (docs/reconstruction.md, "Accuracy") with margin; the
cases are the suite's five at a reduced size to keep the test short.
"""

import warnings

import numpy as np
import pytest

from dynamicverse.reconstruction.suite import SUITE, ablation, build_case

SIZE = dict(num_frames=16, height=96, width=160)


@pytest.fixture(scope="module")
def results():
    out = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for case in SUITE:
            rows, _ = ablation(build_case(case, **SIZE), semantic=True)
            out[case.name] = dict(rows)
    return out


def test_every_case_beats_the_prior_end_to_end(results):
    # measured final/prior AbsRel: 0.63, 0.32, 0.59, 0.43, 0.40; ATE at most 3.7 mm (the tracker's
    # automatic 13-px window at 96 x 160; with the earlier fixed 21 px: 0.61, 0.36, 0.68, 0.41, 0.36; 4.3 mm)
    for name, rows in results.items():
        final, prior = rows["flow_refine"], rows["depth prior"]
        assert final["abs_rel"] < 0.8 * prior["abs_rel"], (name, final["abs_rel"], prior["abs_rel"])
        assert final["delta1"] > prior["delta1"], name
        assert final["ate"] < 0.01, (name, final["ate"])


def test_static_ba_improves_the_camera_initialisation(results):
    init = np.mean([rows["camera_init"]["ate"] for rows in results.values()])
    ba = np.mean([rows["static_ba"]["ate"] for rows in results.values()])
    assert ba < 0.7 * init, (init, ba)  # measured 7.1 -> 2.3 mm (21-px window: 6.7 -> 2.5 mm)


def test_focal_length_from_a_20_percent_wrong_guess(results):
    for name in ("rotation-heavy", "large-objects", "non-rigid"):  # cameras that turn
        assert results[name]["static_ba"]["focal_error"] < 0.1, name  # measured 0.005, 0.016, 0.038 at this size (21 px: 0.043, 0.014, 0.030)
    for name in ("translation-heavy", "near-static"):  # focal unobservable: the guess is kept
        assert results[name]["static_ba"]["focal_error"] == pytest.approx(0.2)


def test_each_depth_stage_does_its_part(results):
    for name, rows in results.items():
        assert rows["nonrigid"]["abs_rel"] < 0.8 * rows["static_ba"]["abs_rel"], name  # measured 0.32-0.63
        assert rows["flow_refine"]["abs_rel"] <= 1.05 * rows["nonrigid"]["abs_rel"], name  # measured 1.00-1.03
        assert rows["masking"]["mask_iou"] > 0.55, name  # semantic masks united with epipolar: 0.61-0.92
