"""Train the bundled default model (mapquality/models/default_model.json) on synthetic maps.

    .venv/bin/python scripts/train_default_model.py [--out mapquality/models/default_model.json] [--seed-offset K]

``--seed-offset K`` trains the same recipe on seeds 901+K..905+K instead: another draw of
training maps, to see how much a model's behaviour depends on which maps it saw (the README's
"Short recordings" used K = 10 and 20).

Training seeds (900+) are disjoint from every seed the tests, benchmarks and sample maps use, so
no figure in the README is measured on a map the default model was trained on.

More paper maps were tried (seeds 901-904, with and without the small ones): on the held-out
paper seeds 21 and 22 they scored accuracy 0.825-0.833 against 0.808 for this recipe (balanced
0.778-0.786 against 0.776), but on the real Ouster frames as posed (``bench/realdata.py --model
M``) they flagged 35-41 patches, 1.1-1.4% of the points, against 3 patches, 0.07%: more flags on
a map that has no known error, so this recipe stays.

The bundled file was fitted on 2026-12-14 by an earlier version of the features and is not what
this script makes today (README, "Accuracy", row (f): the spread of three of today's draws on
the real scans, and where the bundled model lies in it).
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
    ap.add_argument("--seed-offset", type=int, default=0, help="train on seeds 901+K..905+K (another draw)")
    args = ap.parse_args()
    training = [(preset, seed + args.seed_offset) for preset, seed in TRAINING]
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
