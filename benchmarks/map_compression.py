"""Map compression, as the paper's Fig. 3, on the synthetic world: a thin script over
`keyplaces run --keep-descriptors` and `keyplaces compression` (see that command for the maps,
the queries and the bytes).

    python3 benchmarks/map_compression.py --out results/map_compression              # the default world
    python3 benchmarks/map_compression.py --config configs/office-5areas.yaml --seed 3 --out /tmp/mc

The run goes to OUT/run; `compression.json`, `compression.png` and the table come from the command.
Other options (`--min-gap`, `--distance-m`, `--angle-deg`) are passed to `keyplaces compression`.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
from pathlib import Path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=Path("results/map_compression"))
    parser.add_argument("--config", type=Path, default=None, help="YAML config of the run (default: the defaults)")
    parser.add_argument("--seed", type=int, default=None, help="synthetic world seed (default: the config's)")
    args, compression_options = parser.parse_known_args()
    env = {**os.environ, **{v: "1" for v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")}}
    run = [sys.executable, "-m", "keyplaces", "run", "--out", str(args.out / "run"), "--keep-descriptors",
           "--no-progress"]
    with tempfile.TemporaryDirectory() as tmp:
        if args.config is not None or args.seed is not None:
            import yaml

            settings = yaml.safe_load(args.config.read_text()) if args.config is not None else {}
            if args.seed is not None:
                settings.setdefault("synthetic", {})["seed"] = args.seed
            config = Path(tmp) / "config.yaml"
            config.write_text(yaml.safe_dump(settings))
            run += ["--config", str(config)]
        subprocess.run(run, check=True, env=env)
    subprocess.run([sys.executable, "-m", "keyplaces", "compression", str(args.out / "run"), *compression_options],
                   check=True, env=env)


if __name__ == "__main__":
    main()
