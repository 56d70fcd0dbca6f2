"""The Ray launcher (``matchgs_train.tools.ray_datagen``) on a local Ray instance: two shards as
two Ray tasks give the same dataset as one ``tools/datagen/shard.sh`` run. Skips without Ray
(not a dependency: ``pip install ray``) or without the release binary."""
import os
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import REPO

SETTINGS = dict(SCENES="3", WIDTH="64", HEIGHT="48", GAUSSIANS_INDOOR="12000", GAUSSIANS_OUTDOOR="12000", VIEWS="6")


def files(root: Path) -> dict:
    """Every file but those with timings; the root replaced in configurations (absolute paths)."""
    out = {}
    for p in sorted(root.rglob("*")):
        rel = str(p.relative_to(root))
        if not p.is_file() or "/meta/" in rel or rel.endswith(("report.json", "manifest.json")):
            continue
        data = p.read_bytes()
        if rel.endswith("config.json"):
            data = data.replace(str(root).encode(), b"ROOT")
        out[rel] = data
    return out


def test_two_ray_tasks_make_the_same_dataset_as_one_shard(matchgs_bin, tmp_path):
    pytest.importorskip("ray")
    assets = tmp_path / "assets"
    subprocess.run([matchgs_bin, "datagen", "library", "--example", "--assets", str(assets)], check=True,
                   capture_output=True)
    env = dict(os.environ, MATCHGS_BIN=matchgs_bin, ASSETS=str(assets), **SETTINGS)
    single = tmp_path / "single"
    subprocess.run(["bash", os.path.join(REPO, "tools", "datagen", "shard.sh"), str(single), "0", "1"], env=env,
                   check=True, capture_output=True)
    ray_root = tmp_path / "ray"
    p = subprocess.run([sys.executable, "-m", "matchgs_train.tools.ray_datagen", str(ray_root), "--shards", "2",
                        "--num-cpus", "2"], env=dict(env, PYTHONPATH=os.path.join(REPO, "python")),
                       capture_output=True, text=True)
    assert p.returncode == 0, p.stdout + p.stderr
    assert "shard 0/2" in p.stdout and "shard 1/2" in p.stdout
    a, b = files(single), files(ray_root)
    assert sorted(a) == sorted(b)
    assert [k for k in a if a[k] != b[k]] == []
    assert any(k.endswith("manifest.json") for k in map(str, (ray_root / "scene_0002").iterdir()))
