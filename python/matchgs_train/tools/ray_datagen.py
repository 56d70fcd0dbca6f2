"""A many-scene dataset on a Ray cluster: one Ray task per shard of ``tools/datagen/shard.sh``.

    python -m matchgs_train.tools.ray_datagen ROOT --shards 32 [--address auto] [--cpus-per-shard 4]

Every task runs ``shard.sh ROOT INDEX SHARDS`` on some node (the repository, the release binary
and the asset library must be at the same paths on every node, or set ``MATCHGS_BIN`` and
``ASSETS``, which are passed on to the tasks together with the other ``shard.sh`` settings:
SCENES, WIDTH, HEIGHT, GAUSSIANS_INDOOR, GAUSSIANS_OUTDOOR, VIEWS, INDOOR_SHARE, FEATURES,
APPEARANCE). Shards are deterministic and resumable, so a failed task is retried by Ray
(``--retries``) or by running the same command again, and the result is the same files as one
``shard.sh ROOT 0 1``. Without ``--address`` a local Ray instance is started (``--num-cpus``).
Ray is not a dependency of the package: ``pip install ray``.
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[3]
SHARD_SH = REPO / "tools" / "datagen" / "shard.sh"
PASSED_ON = ("MATCHGS_BIN", "ASSETS", "SCENES", "WIDTH", "HEIGHT", "GAUSSIANS_INDOOR", "GAUSSIANS_OUTDOOR",
             "VIEWS", "INDOOR_SHARE", "FEATURES", "APPEARANCE")


def run_shard(root: str, index: int, count: int, env: dict, threads: int) -> str:
    """Runs one shard; returns its last output line. Raises with the shard's output on failure."""
    full = dict(os.environ, **env, THREADS=str(threads))
    p = subprocess.run(["bash", str(SHARD_SH), root, str(index), str(count)], env=full,
                       capture_output=True, text=True)
    if p.returncode != 0:
        raise RuntimeError(f"shard {index}/{count} failed ({p.returncode}):\n{p.stdout[-2000:]}{p.stderr[-2000:]}")
    return (p.stdout.strip().splitlines() or [""])[-1]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("root", help="the dataset root (shared by every node)")
    ap.add_argument("--shards", type=int, required=True, help="number of Ray tasks")
    ap.add_argument("--address", default=None, help="a running Ray cluster ('auto'), else a local one")
    ap.add_argument("--num-cpus", type=int, default=None, help="CPUs of the local Ray instance")
    ap.add_argument("--cpus-per-shard", type=int, default=1, help="CPUs each task reserves (its render threads)")
    ap.add_argument("--retries", type=int, default=2, help="Ray retries of a failed task")
    a = ap.parse_args(argv)
    if a.shards < 1 or a.cpus_per_shard < 1:
        ap.error("--shards and --cpus-per-shard must be at least 1")
    try:
        import ray
    except ImportError:
        sys.exit("ray_datagen: Ray is not installed (pip install ray)")
    ray.init(address=a.address, num_cpus=None if a.address else a.num_cpus, include_dashboard=False,
             log_to_driver=False)
    env = {k: os.environ[k] for k in PASSED_ON if k in os.environ}
    task = ray.remote(num_cpus=a.cpus_per_shard, max_retries=a.retries)(run_shard)
    root = str(Path(a.root).resolve())
    futures = [task.remote(root, i, a.shards, env, a.cpus_per_shard) for i in range(a.shards)]
    for line in ray.get(futures):
        print(line)
    ray.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
