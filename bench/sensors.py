"""The bundled model on other sensors: synthetic maps of the same town seen by other scanners.

    .venv/bin/python bench/sensors.py [--model M] [--seeds 801 802] [--retrain]

The bundled model is trained on one simulated scanner (16 beams, 10 Hz, 2 cm range noise, failed
scan matches of 2-6 s). Users have others. Each variant below changes the scanner (or the length of
the failed scan matches) of the ``small`` preset; everything else (town, route, drift, truth rule)
stays. Printed per variant, on maps of seeds ``--seeds`` (not used in any training): patch-level
accuracy and balanced accuracy (three classes), stage-1 accuracy and balanced accuracy
(plausible vs suspicious), the share of patches truly suspicious and the share flagged.

``--retrain`` also fits a model on two maps of the variant itself (seeds 806, 807, truth labels:
what hand-labelling a map or two of one's own sensor gives) and scores it on the same test maps.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import CACHE, table  # noqa: E402
from accuracy import scores, stage1_scores  # noqa: E402

from mapquality.pipeline import MapQualityModel, default_model_path, prepare  # noqa: E402

#: name -> (what it is, SynthConfig overrides of the ``small`` preset)
VARIANTS: dict[str, tuple[str, dict]] = {
    "trained": ("16 beams, 10 Hz, 2 cm (as trained)", {}),
    "32b-20hz": ("32 beams, 20 Hz, 2 cm", dict(n_beams=32, scan_rate_hz=20.0, fov_deg=(-25.0, 15.0))),
    "1cm-32b": ("32 beams, 20 Hz, 1 cm", dict(n_beams=32, scan_rate_hz=20.0, fov_deg=(-25.0, 15.0),
                                             noise_sigma_m=0.01)),
    "3cm": ("16 beams, 10 Hz, 3 cm", dict(noise_sigma_m=0.03)),
    "64b-1cm": ("64 beams, 10 Hz, 1 cm", dict(n_beams=64, fov_deg=(-22.5, 22.5), noise_sigma_m=0.01)),
    "short-errors": ("16 beams, 2 cm, failed matches of 0.1-0.6 s", dict(local_duration_s=(0.1, 0.6))),
}
RETRAIN_SEEDS = (806, 807)


def variant_map(name: str, seed: int):
    """The ``small`` preset with the variant's scanner, cached as NPZ under bench/.cache."""
    from mapquality.io import read_map, write_map
    from mapquality.synth import synthesize
    from mapquality.synth.config import preset_config

    CACHE.mkdir(parents=True, exist_ok=True)
    path = CACHE / f"sensor_{name}_{seed}.npz"
    if not path.exists():
        cfg = dataclasses.replace(preset_config("small"), **VARIANTS[name][1])
        write_map(path, synthesize(config=cfg, seed=seed))
    return read_map(path)


def evaluate(model: MapQualityModel, maps: list) -> dict:
    truth, pred = [], []
    for pm in maps:
        truth.append(pm.point_labels_to_patch(pm.pmap.labels))
        pred.append(np.asarray(model.predict(pm).patch_pred))
    t, p = np.concatenate(truth), np.concatenate(pred)
    s, s1 = scores(t, p), stage1_scores(t, p)
    return {"acc": s["accuracy"], "bal": s["balanced_accuracy"], "s1 acc": s1["accuracy"],
            "s1 bal": s1["balanced_accuracy"], "truly susp.": float((t[t > 0] > 1).mean()),
            "flagged": float((p[t > 0] > 1).mean())}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", type=Path, default=None, help="model JSON (default: the bundled model)")
    ap.add_argument("--seeds", type=int, nargs="+", default=[801, 802])
    ap.add_argument("--retrain", action="store_true", help="also fit on two maps of each variant")
    args = ap.parse_args()
    model = MapQualityModel.load(args.model or default_model_path())
    rows = []
    for name, (what, _) in VARIANTS.items():
        t0 = time.perf_counter()
        test = [prepare(variant_map(name, s), model.config) for s in args.seeds]
        r = evaluate(model, test)
        rows.append([what, "bundled", *r.values(), time.perf_counter() - t0])
        if args.retrain:
            t0 = time.perf_counter()
            own = MapQualityModel(model.config).fit(
                [prepare(variant_map(name, s), model.config) for s in RETRAIN_SEEDS])
            r = evaluate(own, test)
            rows.append([what, f"fit on seeds {RETRAIN_SEEDS[0]}, {RETRAIN_SEEDS[1]}", *r.values(),
                         time.perf_counter() - t0])
        print(f"{name}: done", file=sys.stderr, flush=True)
    print(f"model: {args.model or default_model_path()}; test seeds {args.seeds} of the small preset\n")
    print(table(rows, ["scanner", "model", "acc", "bal", "s1 acc", "s1 bal", "truly susp.", "flagged", "s"]))


if __name__ == "__main__":
    main()
