"""Ray tasks (a real local Ray instance) build the same bytes as local workers."""

import pytest

from dynamicverse.pipeline.building import build
from pipeline_helpers import SMALL, STAGES, counts, dataset_files

ray = pytest.importorskip("ray")


@pytest.fixture
def local_ray():
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


def test_ray_executor_equals_local(tmp_path, local_ray):
    options = {"scenes": 3, **SMALL}
    report = build("synthetic", tmp_path, tmp_path / "ray", builder_options=options, executor="ray", workers=2, progress=False)
    assert report.scenes == 3 and report.stage_runs == counts(STAGES, 3) and report.failed == []
    assert ray.is_initialized()  # a running instance is used, not shut down
    build("synthetic", tmp_path, tmp_path / "local", builder_options=options, progress=False)
    assert dataset_files(tmp_path / "ray") == dataset_files(tmp_path / "local")
