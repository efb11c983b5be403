"""Train the bundled airborne model (mapquality/models/aerial_model.json) on synthetic surveys.

    .venv/bin/python scripts/train_aerial_model.py [--out mapquality/models/aerial_model.json]

Stage 1 (plausible vs suspicious, with its spatial-only twin for maps without time) is learnt
from three synthetic airborne surveys of the town (``mapquality.synth`` preset ``aerial``, seeds
906-908, disjoint from every seed the tests and benchmarks use). Stage 2 (the cause) and the
spatial-only stage 1 (for surveys without GPS time) are the street-level default model's, and stage 1 leaves out what is no evidence from the air (``UNUSED_FEATURES``). A nadir scanner sees a spot once per flight line, so the synthetic
surveys have no local error that the truth rule can see (a glitch within a line shows only
against other lines, minutes later) and stage 2 has nothing to tell apart there; it is learnt
where both causes occur. Run ``scripts/train_default_model.py`` first when that model changes.

Why the spatial-only stage is the street model's: learnt from these surveys without their time,
it separates little (balanced accuracy 0.70 on its own training maps) and on real surveys it
flooded: without GPS time it flagged 40% of the patches of autzen_trim and 21% of the Lambert-93
tile (one flight line each, nothing to disagree with), and all 96 patches of sample_c in feet
with a line raised 1 ft. The street model's spatial stage flags none of those surveys and finds
60% / 87% of the points a line raised 0.3 / 1 ft doubles (false alarms 0.07 / 0.10);
``bench/realdata.py`` prints the surveys without time.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import time
from pathlib import Path

from mapquality.pipeline import MapQualityModel, default_model_path, prepare
from mapquality.synth import synthesize

TRAINING = (("aerial", 906), ("aerial", 907), ("aerial", 908))
#: What the airborne model does not use: a patch's own roughness, which seen from above is
#: texture (gravel, grass, tiles, crops, a canopy) far more often than a mapping error; and what
#: the patch is rather than whether it disagrees with itself: its orientation, shape and density
#: (in a survey, density says where flight lines overlap, which is where they *can* disagree,
#: and the synthetic town's roofs are flat where real ones are pitched). What it uses is a second
#: layer of points built at another time, the loose second-layer points, how the patch sits
#: with its neighbours, and time. (Measured on the real surveys of ../shared/data as published,
#: autzen_trim and the Lambert-93 tile, one line each, where there is no copy to find: with every
#: feature, models of this recipe flagged 0.3-43% of their patches over the synthetic texture
#: tried (none, up to 4 cm, up to 8 cm); without the roughness but with orientation and density,
#: 3.5-15% (and 17-23% of the small warsaw and autzen-thin tiles); without both, none. Every
#: such flag was over no second layer.)
UNUSED_FEATURES = (
    "x1_inv_mse", "x3_volume_per_xy_area", "thickness_over_sigma", "residual_kurtosis", "outlier_share",
    "flatness", "local_thickness", "thick_cell_share", "cell_offset_spread", "nbr_mean_local_thickness",
    "nbr_mean_thick_cell_share", "x2_inv_z_dot_n", "abs_normal_z", "elongation", "log_rel_density", "degree",
)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parents[1] / "mapquality" / "models" / "aerial_model.json")
    args = ap.parse_args()
    t0 = time.perf_counter()
    street = MapQualityModel.load(default_model_path())
    prepared = []
    for preset, seed in TRAINING:
        pmap = synthesize(preset=preset, seed=seed)
        pmap.source = f"synth:{preset}:{seed}"
        prepared.append(prepare(pmap, street.config))
        print(f"prepared {pmap.source}: {prepared[-1].n_patches} patches ({time.perf_counter() - t0:.0f} s)")
    config = dataclasses.replace(street.config, crf=dataclasses.replace(street.config.crf, stage1_unused=UNUSED_FEATURES))
    model = MapQualityModel(config).fit(
        prepared, spatial_stage=False, provenance={
            "command": "scripts/train_aerial_model.py",
            "platform": "aerial",  # pipeline.trained_on_aerial
            "training_maps": [f"{p}:{s}" for p, s in TRAINING],
            "stage2_from": f"the default model ({', '.join(street.provenance_.get('training_maps', []))})",
            "stage1_spatial_from": f"the default model ({', '.join(street.provenance_.get('training_maps', []))})",
        },
    )
    model.stage2_ = copy.deepcopy(street.stage2_)
    model.stage1_spatial_ = copy.deepcopy(street.stage1_spatial_)
    model.save(args.out)
    print(f"wrote {args.out} ({time.perf_counter() - t0:.0f} s): {model.provenance_['labelled_patches']}")


if __name__ == "__main__":
    main()
