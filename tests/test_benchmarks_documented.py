"""Benchmarks whose documented runs a test runs: benchmarks/object_masks_ba.py as written; benchmarks/catalog_scale.py at a small size (its documented runs take minutes)."""

from __future__ import annotations

import os
import re
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_catalog_scale_benchmark_prints_every_figure(tmp_path):
    """The script as documented, with a small catalog, one repeat and forked workers only: it
    builds, opens, appends and merges, and prints the workers' memory for 1 and 8 workers with
    the one-shard dataset's figure subtracted."""
    out = subprocess.run([sys.executable, "benchmarks/catalog_scale.py", "--frames", "20000", "--repeats", "1", "--no-baseline",
                          "--contexts", "fork", "--keep", str(tmp_path)], cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert out.returncode == 0, out.stderr[-3000:]
    text = out.stdout
    frames = int(re.search(r"catalog: [\d,]+ scenes, ([\d,]+) frames", text).group(1).replace(",", ""))
    assert frames >= 20000
    assert float(re.search(r"open_dataset: +([\d.]+) s", text).group(1)) > 0
    assert float(re.search(r"append one 100-frame scene: median ([\d.]+) s", text).group(1)) > 0
    costs = {int(w): (float(c), float(big), float(base)) for w, c, big, base in
             re.findall(r"workers \(fork, (\d)\): .* costs (-?[\d.]+) MB \(([\d.]+) - ([\d.]+)\)", text)}
    assert sorted(costs) == [1, 8], text
    for cost, big, base in costs.values():
        assert base > 100 and abs(cost - (big - base)) <= 1  # (printed rounded); main + workers hold the interpreter and torch at least
    assert costs[8][2] > costs[1][2]  # 8 workers hold more than one
    assert "workers (fork): the catalog in 8 workers costs" in text


def test_object_masks_ba_benchmark_as_documented():
    """``python benchmarks/object_masks_ba.py`` as docs/pipeline.md runs it: the objects' masks as
    Stage I's semantic masks improve the stored dynamic mask and the depth on the suite (0.581 ->
    0.686 IoU, AbsRel 0.0462 -> 0.0454 measured), and the cameras stay at the millimetre level
    (ATE 1.06x, documented as a cost)."""
    out = subprocess.run([sys.executable, "benchmarks/object_masks_ba.py"], cwd=ROOT, capture_output=True, text=True, timeout=1200)
    assert out.returncode == 0, out.stderr[-3000:]
    mean = next(line for line in out.stdout.splitlines() if line.startswith("| mean |"))
    cells = [float(c) for c in mean.strip("|").split("|")[1:]]
    found_iou, none, objects, truth = cells[1], cells[2:7], cells[7:12], cells[12:17]
    assert found_iou > 0.62
    assert objects[0] > none[0] + 0.07 and truth[0] > objects[0]  # stored dynamic-mask IoU: none < objects < oracle
    assert objects[3] <= none[3]  # depth AbsRel not worse with the objects' masks
    assert objects[1] < 0.004 and objects[1] / none[1] < 1.15  # ATE: millimetres, the documented cost
