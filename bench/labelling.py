"""How many hand labels does a new scanner need? *Next most uncertain* against random picks.

    .venv/bin/python bench/labelling.py [--variant 64b-1cm] [--map 806] [--test 801 802]
                                        [--budgets 25 50 100 200 400]

A user whose scanner is unlike the bundled model's opens a map of it in the inspector, labels
patches and retrains. Simulated here on a scanner of ``bench/sensors.py`` (the ``small`` town;
default the 64-beam 1 cm scanner, on which the bundled model is weakest): patches of one map
(``--map``) are labelled with their true label (the majority of their points, given to every
point of the patch, as the inspector's patch labelling does), chosen either

* ``uncertain``: the least confident unlabelled patches under the current model, in rounds (the
  bundled model first, then the model retrained at the previous budget): what *next most
  uncertain* offers, one patch after another;
* ``random``: patches drawn at random (``--draws`` fixed draws, each budget holding the smaller
  ones of its draw; their spread shows how much one map's labels vary);

after each budget a model is fitted on those labels alone, and one on those labels beside the
bundled synthetic maps (``+ synthetic``: ``mapquality.pipeline.PRIOR_MAPS``, what the inspector's
retrain fits by default), each scored on unseen maps of the same scanner (``--test``): accuracy
and balanced accuracy (three classes), stage-1 accuracy and balanced accuracy. The *uncertain*
picks follow the labels-alone model. For reference: the bundled model, a model fitted on the
synthetic maps alone (they are of the same synthetic town as the test maps, unlike a user's
scene: the part of ``+ synthetic`` that the labels add is the difference to this row), and
models fitted on every patch of the map, alone and beside the synthetic maps.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import table  # noqa: E402
from sensors import VARIANTS, evaluate, variant_map  # noqa: E402

from mapquality.errors import TrainingDataError  # noqa: E402
from mapquality.pipeline import MapQualityModel, default_model_path, prepare, prior_maps  # noqa: E402


def point_labels(pm, truth: np.ndarray, chosen: np.ndarray) -> np.ndarray:
    """(N,) uint8: every point of a chosen patch gets the patch's label, the rest 0."""
    lab = np.zeros(pm.pmap.n_points, dtype=np.uint8)
    a = pm.patches.assignment
    on = np.zeros(pm.n_patches, dtype=bool)
    on[chosen] = True
    inside = a >= 0
    sel = np.zeros(a.shape[0], dtype=bool)
    sel[inside] = on[a[inside]]
    lab[sel] = truth[a[sel]]
    return lab


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--variant", default="64b-1cm", choices=sorted(VARIANTS))
    ap.add_argument("--map", type=int, default=806, help="seed of the map the user labels")
    ap.add_argument("--test", type=int, nargs="+", default=[801, 802])
    ap.add_argument("--budgets", type=int, nargs="+", default=[25, 50, 100, 200, 400])
    ap.add_argument("--draws", type=int, default=3, help="random draws")
    args = ap.parse_args()
    budgets = sorted(set(args.budgets))
    bundled = MapQualityModel.load(default_model_path())
    cfg = bundled.config
    pm = prepare(variant_map(args.variant, args.map), cfg)
    test = [prepare(variant_map(args.variant, s), cfg) for s in args.test]
    truth = pm.point_labels_to_patch(pm.pmap.labels)
    labelled = np.flatnonzero(truth > 0)
    print(f"scanner: {VARIANTS[args.variant][0]}; labelling map seed {args.map} ({labelled.size} patches "
          f"with a label), scored on seeds {args.test}\n")

    rows = [["bundled model", "-", "-", *evaluate(bundled, test).values(), 0.0]]
    t0 = time.perf_counter()
    full = MapQualityModel(cfg).fit([pm], [pm.pmap.labels], spatial_stage=False)
    rows.append(["every patch", labelled.size, "-", *evaluate(full, test).values(), time.perf_counter() - t0])
    prior = prior_maps(cfg)
    n_prior = len(prior)

    def with_prior(lab: np.ndarray) -> MapQualityModel:
        return MapQualityModel(cfg).fit([*prior, pm], [None] * n_prior + [lab], spatial_stage=False)

    t0 = time.perf_counter()
    alone = MapQualityModel(cfg).fit(prior, spatial_stage=False)
    rows.append(["synthetic maps alone", 0, "-", *evaluate(alone, test).values(), time.perf_counter() - t0])
    t0 = time.perf_counter()
    rows.append(["every patch + synthetic", labelled.size, "-", *evaluate(with_prior(pm.pmap.labels), test).values(),
                 time.perf_counter() - t0])

    runs = [("uncertain", None)] + [(f"random {k + 1}", np.random.default_rng(k).permutation(labelled))
                                    for k in range(args.draws)]
    for strategy, draw in runs:
        model, chosen = bundled, np.zeros(0, dtype=np.int64)
        for b in budgets:
            t0 = time.perf_counter()
            if draw is not None:
                chosen = draw[:b]
            else:
                conf = np.asarray(model.predict(pm).patch_confidence, dtype=np.float64).copy()
                conf[chosen] = np.inf
                conf[truth == 0] = np.inf  # a patch with no labelled point cannot be labelled
                new = np.argsort(conf, kind="stable")[: b - chosen.size]
                chosen = np.concatenate([chosen, new[np.isfinite(conf[new])]])
            lab = point_labels(pm, truth, chosen)
            counts = np.bincount(truth[chosen], minlength=4)[1:]
            try:
                fitted = MapQualityModel(cfg).fit([pm], [lab], spatial_stage=False)
            except TrainingDataError as exc:
                rows.append([strategy, b, "/".join(map(str, counts)), *["-"] * 6, time.perf_counter() - t0])
                print(f"{strategy} {b}: {exc}", file=sys.stderr)
                continue
            model = fitted
            rows.append([strategy, b, "/".join(map(str, counts)), *evaluate(model, test).values(),
                         time.perf_counter() - t0])
            t0 = time.perf_counter()
            rows.append([f"{strategy} + synthetic", b, "/".join(map(str, counts)),
                         *evaluate(with_prior(lab), test).values(), time.perf_counter() - t0])
            print(f"{strategy} {b}: done", file=sys.stderr, flush=True)
    print(table(rows, ["labels", "patches", "1/2/3", "acc", "bal", "s1 acc", "s1 bal", "truly susp.",
                       "flagged", "s"]))


if __name__ == "__main__":
    main()
