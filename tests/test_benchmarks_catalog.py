"""benchmarks/catalog_scale.py runs end to end at a small size (the documented runs take minutes)."""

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
