"""A build killed with SIGKILL at any point and resumed gives the dataset of an uninterrupted build."""

import os
import signal
import subprocess
import sys
import time

from dynamicverse import open_dataset
from dynamicverse.io.validate import validate_dataset
from dynamicverse.pipeline.building import build
from pipeline_helpers import SMALL, dataset_files

OPTIONS = {"scenes": 12, **SMALL}


def complete_parts(out) -> list[str]:
    parts = out / ".dynamicverse" / "parts"
    return sorted(n for n in os.listdir(parts) if not n.startswith(".")) if parts.is_dir() else []


def start_build(root, out, *extra):
    command = [sys.executable, "-m", "dynamicverse", "build", "synthetic", "--root", str(root), "--out", str(out), "--resume", "--quiet", *extra]
    command += [arg for key, value in OPTIONS.items() for arg in ("--option", f"{key}={value}")]
    return subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)


def kill_when(proc, ready, timeout=120.0) -> None:
    """SIGKILL the build's process group as soon as ``ready()`` holds."""
    deadline = time.monotonic() + timeout
    while not ready():
        assert proc.poll() is None, f"the build ended before it could be killed: {proc.stderr.read().decode()[-2000:]}"
        assert time.monotonic() < deadline, "timed out waiting for the build"
        time.sleep(0.005)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL


def test_sigkill_then_resume_equals_an_uninterrupted_build(tmp_path):
    reference = build("synthetic", tmp_path, tmp_path / "reference", builder_options=OPTIONS, progress=False)
    out = tmp_path / "out"

    kill_when(start_build(tmp_path, out), lambda: len(complete_parts(out)) >= 1)
    done = complete_parts(out)
    assert 1 <= len(done) < 12 and not (out / "manifest.json").exists()
    assert not [n for n in os.listdir(out) if n.startswith("shard-")]  # no shard under a final name yet
    for name in done:  # every part under its final name is a complete dataset
        assert validate_dataset(str(out / ".dynamicverse" / "parts" / name)).ok

    kill_when(start_build(tmp_path, out), lambda: len(complete_parts(out)) >= len(done) + 2)  # killed again
    resumed = build("synthetic", tmp_path, out, builder_options=OPTIONS, resume=True, progress=False)
    assert resumed.reused >= len(done) + 2 and resumed.built == 12 - resumed.reused and resumed.failed == []

    assert dataset_files(out) == dataset_files(tmp_path / "reference")
    ours, theirs = open_dataset(out), open_dataset(tmp_path / "reference")
    assert ours.manifest["shards"] == theirs.manifest["shards"] and ours.scenes.equals(theirs.scenes) and ours.frames.equals(theirs.frames)
    assert reference.scenes == resumed.scenes == 12
    assert not [n for n in os.listdir(out / ".dynamicverse" / "parts") if n.startswith(".")]  # the killed runs' leftovers are gone

    # Killed while assembling a new dataset over the old one (writing its first shard): readers
    # see the old one, whole, until the new one is committed.
    (tmp_path / "png.toml").write_text('[write]\nrgb_format = "png"\n')
    kill_when(start_build(tmp_path, out, "--config", str(tmp_path / "png.toml")),
              lambda: any(n.startswith(".shard-") for n in os.listdir(out)))
    assert dataset_files(out) == dataset_files(tmp_path / "reference") and validate_dataset(str(out)).ok
    build("synthetic", tmp_path, out, builder_options=OPTIONS, resume=True, progress=False)
    assert dataset_files(out) == dataset_files(tmp_path / "reference")
