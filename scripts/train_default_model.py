"""Train the bundled default model (mapquality/models/default_model.json) on synthetic maps.

    .venv/bin/python scripts/train_default_model.py [--out mapquality/models/default_model.json] [--seed-offset K ...]

The recipe is two ``paper`` and three ``small`` maps (seeds 901-905), in three draws: seeds
901+K..905+K for K = 0, 10 and 20, fifteen maps in all (``--seed-offset K`` alone trains one
draw). Training seeds (900+) are disjoint from every seed the tests, benchmarks and sample maps
use, so no figure in the README is measured on a map the default model was trained on.

Why three draws: one draw's model depended on which maps it saw (three draws flagged 0.11 to
0.22 of the real fast_gicp pair as registered, in the version before), and the bundled file of
that recipe could no longer be made again after the features changed. In the runs made while
choosing (2026-12-22, ``mapquality evaluate --model M`` pooled over the held-out ``paper``
seeds 11, 12, 21 and 22, and ``bench/realdata.py --model M``) the three draws together scored
accuracy 0.809, balanced 0.766, against 0.790 / 0.756 for the first draw alone, and found more
of the fast_gicp pair's 5 cm shift (0.49 against 0.32), with as many flags on the real scans as
registered (0.19 of the pair's points, 113 of the Ouster frames' 773 patches, against 0.20 and
105).

More paper maps in one draw were tried before (seeds 901-904, with and without the small ones):
on the held-out paper seeds they scored higher, but flagged far more of the real Ouster frames as
posed, a map with no known error (``bench/realdata.py --model M``), so the draw stays two paper
maps to three small ones.

The file is what this script makes: ``tests/test_pipeline.py`` does not retrain it (eight minutes
here), but the model's ``provenance`` says the command and the training maps, and the fit is
deterministic (two runs of the script gave the same model but for ``trained_at`` and
``train_seconds``).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from mapquality.pipeline import MapQualityModel, prepare
from mapquality.synth import synthesize

TRAINING = (("paper", 901), ("paper", 902), ("small", 903), ("small", 904), ("small", 905))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parents[1] / "mapquality" / "models" / "default_model.json")
    ap.add_argument("--seed-offset", type=int, nargs="+", default=[0, 10, 20],
                    help="train on seeds 901+K..905+K for each K (default: the three draws 0, 10, 20)")
    args = ap.parse_args()
    training = [(preset, seed + k) for k in args.seed_offset for preset, seed in TRAINING]
    t0 = time.perf_counter()
    prepared = []
    for preset, seed in training:
        pmap = synthesize(preset=preset, seed=seed)
        pmap.source = f"synth:{preset}:{seed}"
        prepared.append(prepare(pmap))
        print(f"prepared {pmap.source}: {prepared[-1].n_patches} patches ({time.perf_counter() - t0:.0f} s)")
    model = MapQualityModel().fit(
        prepared, provenance={"command": "scripts/train_default_model.py", "training_maps": [f"{p}:{s}" for p, s in training]}
    )
    model.save(args.out)
    print(f"wrote {args.out} ({time.perf_counter() - t0:.0f} s): {model.provenance['labelled_patches']}")


if __name__ == "__main__":
    main()
