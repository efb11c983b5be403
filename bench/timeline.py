"""When did the map go wrong? The recording times ``classify`` reports, against the true ones.

    .venv/bin/python bench/timeline.py [--preset paper] [--train 1 2 3] [--test 11 12 21 22]

Every synthetic map records its failed scan matches (``metadata["local_errors"]``: the time
windows during which the simulated scan matcher placed everything wrongly). With the bundled model
(trained on seeds 901-905, so every map here is unseen), :func:`mapquality.timeline.error_windows`
turns the per-point labels into time windows; this prints, per ``min_share``:

* found: true failed-scan-match windows that a reported local-error window overlaps (1 s slack);
* false windows: reported local-error windows that overlap no true one;
* start error: median |reported start - true start| over the windows found, seconds.

Side by side, a baseline without the classifier: the same windows made from the second-layer
evidence alone (per second, the mean ``doubled_share`` of the patches its points are in, thresholded
at each value of the grid) -- what a map's raw "is there a copy here" evidence gives without
learning. ``min_share`` (and the baseline's threshold) are chosen on the training seeds (most found
minus false, fewest false on ties) and then read off the test seeds, which are not looked at to
choose. Loop-closure windows have no single true time (a revisit after drift is wrong all along):
for them it prints how many there are and the share of their points the truth calls loop closures.

It also asks which side of a disagreement the odd-one-out evidence (``LayerStats.odd_share`` above
``confirmed_share``: a patch's own layer built in fewer seconds than the copy over it) marks: of
the flagged points the truth calls failed-match data, those built during a failed match (the
wrong side) against those built outside it (the surface the ghost lies on); of those it calls
loop-closure data, those built after the drift began against those built before.

Where: for each failed scan match of the test maps, the flagged points the truth calls local
errors built during it, and whether half of them or more lie in one region of
:mod:`mapquality.regions` (and that region's rank in the list ``classify`` prints); and how much of
the first five regions is truly suspicious.

``--other-end``: for the loop-closure windows, the time a window names as the other end of its
loop (``TimeWindow.revisited_s``: when the copies from another pass over its patches were built)
against the truth. Each test map is simulated again (``mapquality.synth.simulate``, for the true
positions), and for the window's loop-flagged points that the truth calls loop closures, their
true far co-observations (same true surface, within 0.3 m in the true frame, built 30 s or more
apart: what the truth rule compared them with) are found; the printed *partner share* is the
share of those points with such a co-observation built within 10 s of the named time, beside
the same share at random times of the recording (20 draws, their mean).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import synth_map, synth_metadata, table  # noqa: E402

from mapquality.pipeline import (  # noqa: E402
    MapQualityModel,
    default_model_path,
    error_regions_of,
    odd_points,
    prepare,
)
from mapquality.timeline import MIN_SHARE, error_windows  # noqa: E402

GRID = (0.1, 0.15, 0.2, 0.3, 0.4, 0.5)


def score_windows(windows, truth: list[tuple[float, float]]) -> tuple[int, int, list[float]]:
    """(true windows found, reported windows on no true one, start errors of those found)."""
    local = [(w.start_s, w.end_s) for w in windows if w.label == 2]
    found, starts = 0, []
    for t0, t1 in truth:
        hits = [a for a, b in local if a <= t1 + 1.0 and b >= t0 - 1.0]
        if hits:
            found += 1
            starts.append(min(abs(a - t0) for a in hits))
    false = sum(not any(a <= t1 + 1.0 and b >= t0 - 1.0 for t0, t1 in truth) for a, b in local)
    return found, false, starts


def run(maps: list[dict], thresholds, method: str) -> list[tuple[float, int, int, int, float]]:
    rows = []
    for thr in thresholds:
        found = false = total = 0
        starts: list[float] = []
        for m in maps:
            wins = error_windows(m["times"], m[method], min_share=thr)
            f, fw, st = score_windows(wins, m["truth"])
            found, false, total, starts = found + f, false + fw, total + len(m["truth"]), starts + st
        rows.append((thr, found, total, false, float(np.median(starts)) if starts else float("nan")))
    return rows


def other_end(preset: str, seeds: list[int]) -> None:
    """The ``--other-end`` measurement of the module docstring."""
    from scipy.spatial import cKDTree

    from mapquality.pipeline import time_windows
    from mapquality.pointmap import PointMap
    from mapquality.synth import preset_config, simulate

    model = MapQualityModel.load(default_model_path())
    rng = np.random.default_rng(0)
    rows = []
    for seed in seeds:
        run = simulate(preset_config(preset), seed)
        tx, t, surf, lab = run.returns.xyz, run.returns.times_s, run.returns.surface, run.labels
        pm = prepare(PointMap(run.map_xyz, t))
        pred = model.predict(pm)
        tree = cKDTree(tx)
        for w in time_windows(pm, pred) or []:
            if w["label"] != 3:
                continue
            sel = np.flatnonzero((pred.point_pred == 3) & (lab == 3) & (t >= w["start_s"]) & (t <= w["end_s"]))
            if w["revisited_s"] is None or sel.size < 20:
                rows.append([seed, f"{w['from_start_s'][0]:.0f}-{w['from_start_s'][1]:.0f}", "-", "-", "-"])
                continue
            sel = rng.choice(sel, min(sel.size, 1500), replace=False)
            partners = [t[nb[(surf[nb] == surf[i]) & (np.abs(t[nb] - t[i]) >= 30.0)]]
                        for i, nb in zip(sel, (np.asarray(b) for b in tree.query_ball_point(tx[sel], 0.3)))]

            def share(tc: float) -> float:
                return float(np.mean([np.any(np.abs(pt - tc) <= 10.0) for pt in partners]))

            rows.append([seed, f"{w['from_start_s'][0]:.0f}-{w['from_start_s'][1]:.0f}",
                         f"{w['revisited_from_start_s']:.0f}", share(w["revisited_s"]),
                         float(np.mean([share(rng.uniform(t.min(), t.max())) for _ in range(20)]))])
    print(table(rows, ["seed", "loop window s", "other end s", "partner share", "at random times"]))
    named = [r for r in rows if r[2] != "-"]
    if named:
        print(f"\n{len(named)} of {len(rows)} loop-closure windows name an other end; partner share median "
              f"{np.median([r[3] for r in named]):.2f} against {np.median([r[4] for r in named]):.2f} at random times; "
              f"better than random in {sum(r[3] > r[4] for r in named)}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--preset", default="paper")
    ap.add_argument("--train", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--test", type=int, nargs="+", default=[11, 12, 21, 22])
    ap.add_argument("--other-end", action="store_true",
                    help="only measure the loop windows' other end against the truth (simulates the test maps again)")
    args = ap.parse_args()
    if args.other_end:
        other_end(args.preset, args.test)
        return
    model = MapQualityModel.load(default_model_path())
    sets: dict[str, list[dict]] = {}
    loop_rows, side_rows, where_rows = [], [], []
    for name, seeds in (("train", args.train), ("test", args.test)):
        sets[name] = []
        for seed in seeds:
            pmap = synth_map(args.preset, seed)
            meta = synth_metadata(args.preset, seed)
            pm = prepare(pmap, model.config)
            pred = model.predict(pm)
            a = pm.patches.assignment
            # the baseline: each point gets its patch's second-layer share (0 in no patch), and
            # "labelled 2" when that share reaches the threshold -- error_windows then sees the
            # share of a second's points whose patch has that much of a copy
            ds = np.where(a >= 0, pm.layers.doubled_share[np.maximum(a, 0)], 0.0)
            sets[name].append({
                "times": pmap.times_s, "ours": np.asarray(pred.point_pred), "ds": ds, "inside": a >= 0,
                "truth": [(w["t0_s"], w["t1_s"]) for w in meta["local_errors"]],
            })
            if name == "test":
                # which side is the odd one out: flagged points truly of a failed match, built
                # during one (the wrong side) or outside (the side it lies on); flagged points
                # truly of a missed loop closure, built before the drift starts (right) or after
                odd = odd_points(pm)
                flagged = np.asarray(pred.point_pred) >= 2
                during = np.zeros(a.size, dtype=bool)
                for w0, w1 in sets[name][-1]["truth"]:
                    during |= (pmap.times_s >= w0) & (pmap.times_s < w1)
                lab_ = pmap.labels
                drifted = pmap.times_s >= meta["drift_start_s"]
                side_rows.append([seed, *(f"{odd[m].mean():.2f} ({int(m.sum()):,})" for m in (
                    flagged & (lab_ == 2) & during, flagged & (lab_ == 2) & ~during,
                    flagged & (lab_ == 3) & drifted, flagged & (lab_ == 3) & ~drifted))])
                # where: each failed match's flagged displaced data (truly local, built during it),
                # and the region (mapquality.regions) holding most of it
                rows_r, region = error_regions_of(pm, pred)
                one, ranks, caught = 0, [], 0
                for w0, w1 in sets[name][-1]["truth"]:
                    mine = flagged & (lab_ == 2) & (pmap.times_s >= w0) & (pmap.times_s < w1)
                    if not mine.any():
                        continue
                    caught += 1
                    counts = np.bincount(region[mine], minlength=len(rows_r))
                    best = int(counts.argmax())
                    ranks.append(best + 1)
                    one += counts[best] >= 0.5 * mine.sum()
                top = np.isin(region, np.arange(min(5, len(rows_r))))
                susp = lab_ >= 2
                where_rows.append([seed, len(rows_r), f"{caught} / {len(sets[name][-1]['truth'])}", one,
                                   float(np.median(ranks)) if ranks else float("nan"),
                                   round(float(susp[top].mean()), 3) if top.any() else float("nan"),
                                   round(float((top & susp).sum() / max(1, (flagged & susp).sum())), 3)])
                wins = [w for w in error_windows(pmap.times_s, pred.point_pred) if w.label == 3]
                lab = pmap.labels
                t = pmap.times_s
                inw = np.zeros(t.size, dtype=bool)
                for w in wins:
                    inw |= (t >= w.start_s) & (t <= w.end_s)
                inw &= a >= 0
                loop_rows.append([seed, len(wins), round(sum(w.end_s - w.start_s for w in wins), 1),
                                  round(float((lab[inw] == 3).mean()) if inw.any() else float("nan"), 3),
                                  round(float((lab[a >= 0] == 3).mean()), 3)])
    # the baseline as labels: per point 2 where its patch's copy share reaches the threshold
    base_grid = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6)

    def baseline_rows(maps: list[dict]) -> list[tuple[float, int, int, int, float]]:
        rows = []
        for thr in base_grid:
            for m in maps:
                m["base"] = np.where(m["inside"], np.where(m["ds"] >= thr, 2, 1), 0)
            # a slot counts when most of its points are in such patches
            r = run(maps, [0.5], "base")[0]
            rows.append((thr, *r[1:]))
        return rows

    def pick(rows):
        return max(rows, key=lambda r: (r[1] - r[3], -r[3]))[0]

    ours_train, base_train = run(sets["train"], GRID, "ours"), baseline_rows(sets["train"])
    ours_test, base_test = run(sets["test"], GRID, "ours"), baseline_rows(sets["test"])
    pick_ours, pick_base = pick(ours_train), pick(base_train)
    n_true = sum(len(m["truth"]) for m in sets["test"])
    print(f"synthetic {args.preset}: bundled model; train seeds {args.train} (to choose), test seeds {args.test} "
          f"({n_true} failed scan matches)\n")
    header = ["method", "threshold", "train: found", "false", "test: found", "false", "start error s"]
    rows = []
    for label, tr, te, chosen in (("ours (min_share)", ours_train, ours_test, pick_ours),
                                  ("copy evidence alone (doubled_share)", base_train, base_test, pick_base)):
        for a, b in zip(tr, te):
            mark = " <- chosen" if a[0] == chosen else ""
            rows.append([label + mark, a[0], f"{a[1]} / {a[2]}", a[3], f"{b[1]} / {b[2]}", b[3], round(b[4], 2)])
    print(table(rows, header))
    print(f"\nmapquality.timeline.MIN_SHARE = {MIN_SHARE} (the training seeds choose {pick_ours})\n")
    print("which side is the odd one out (mapquality.layers' odd_share above confirmed_share), share of the "
          "flagged points so marked (points):")
    print(table(side_rows, ["seed", "failed match: built during it (wrong side)", "built outside (the side under it)",
                            "loop closure: built after the drift began (wrong)", "built before (right)"]))
    print()
    print("loop-closure windows on the test seeds (no single true time; share of their points the truth "
          "calls loop closures, against the map's share):")
    print(table(loop_rows, ["seed", "windows", "seconds", "truth loop share in them", "map's loop share"]))
    print()
    print("where (mapquality.regions) on the test seeds: failed scan matches with flagged data built during them "
          "(truly local errors), those with half or more of it in one region, that region's rank (median); the "
          "5 first regions' points truly suspicious, and their share of the flagged truly suspicious points:")
    print(table(where_rows, ["seed", "regions", "failed matches flagged", "mostly in one region", "its rank (median)",
                             "top-5 regions: truly suspicious", "share of flagged suspicious"]))


if __name__ == "__main__":
    main()
