"""The top configuration: one frozen dataclass per stage, nested in :class:`PipelineConfig`.

Each stage's config lives beside its code (``SegmentationConfig`` in segmentation.py,
``GraphConfig`` in graph.py); this module adds the CRF's and nests them. Derived defaults (e.g. the
noise sigma when not given) are filled in exactly one place: the stage that needs them, which
records what it used (``PatchSet.sigma_m`` / ``sigma_source``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Literal

from mapquality.errors import ModelFormatError
from mapquality.graph import GraphConfig
from mapquality.segmentation import SegmentationConfig

Flavour = Literal["ours", "paper"]


@dataclass(frozen=True)
class CrfConfig:
    """Learning settings shared by both CRF stages.

    Attributes:
        l2: L2 penalty on the weights (not on the bias), in units of the summed log pseudo-likelihood.
        class_weight: ``"balanced"`` weights each class's pseudo-likelihood terms by
            n_labelled / (2 * n_class), so a rare class counts as much as the common one; None = 1.
        tied_edge_weights: one weight per edge feature for both agreeing pairs (the paper's single
            edge weight) instead of separate weights for (+,+) and (-,-) pairs.
        max_iter: L-BFGS-B iteration cap. Default 2000: the stage-1 step basis makes the
            objective ill-conditioned, and a fit on one labelled map (the inspector's retrain) can
            need more than the old cap of 500 iterations to meet the tolerance.
        use_edges: False drops every edge (node-only logistic regression), an ablation baseline.
        pairwise: ``"agreement"`` rewards agreeing pairs, (+,+) by compatibility and (-,-) by
            incompatibility (DESIGN's form); ``"ising"`` is the paper's ``lambda x_ij y_i y_j``.
            The paper flavour always uses ``"ising"``.
        stage1_steps: quantile steps per stage-1 node feature (see
            :class:`~mapquality.features.FeatureTransform`): stage 1 becomes an additive model of
            monotone steps. Default 6 (on synthetic ``paper`` maps, 0 -> 6 raised unseen-map
            accuracy by ~3.5 points; stage 2, with fewer patches, does better without). Not
            used by the paper flavour.
        stage1_signs: keep the stage-1 weights of the features with a physical direction on
            that side (``mapquality.pipeline.STAGE1_SIGNS``: a doubled, thick or badly aligned
            patch is never evidence of a plausible one, a flat one never of a suspicious one),
            steps included, so each such feature's effect is monotone the right way. Without it
            the fit may give one of two correlated evidence features the wrong sign to offset the
            other, which holds on maps like the training maps but not on another sensor's.
            Not used by the paper flavour. Model files written before the setting load with
            False (what they were trained with).
        stage1_unused: names of stage-1 node features whose weights are held at 0 (steps
            included): evidence that does not hold for the data a model is made for. The
            airborne model (``scripts/train_aerial_model.py``) leaves out a patch's own
            roughness, which from above is texture (gravel, grass, tiles, crops), not a mapping
            error. Not used by the paper flavour.
    """

    l2: float = 1.0
    class_weight: Literal["balanced"] | None = "balanced"
    tied_edge_weights: bool = False
    max_iter: int = 2000
    use_edges: bool = True
    pairwise: Literal["agreement", "ising"] = "agreement"
    stage1_steps: int = 6
    stage1_signs: bool = True
    stage1_unused: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if self.pairwise not in ("agreement", "ising"):
            raise ValueError(f"CrfConfig.pairwise must be 'agreement' or 'ising', got {self.pairwise!r}")
        if not self.l2 >= 0:
            raise ValueError(f"CrfConfig.l2 must be >= 0, got {self.l2}")
        if self.class_weight not in (None, "balanced"):
            raise ValueError(f"CrfConfig.class_weight must be None or 'balanced', got {self.class_weight!r}")
        if self.max_iter < 1:
            raise ValueError(f"CrfConfig.max_iter must be >= 1, got {self.max_iter}")
        if not (isinstance(self.stage1_steps, int) and 0 <= self.stage1_steps <= 64):
            raise ValueError(f"CrfConfig.stage1_steps must be an integer in 0..64, got {self.stage1_steps!r}")


#: ``same_pose_s`` of the model files written before it was a setting (they were trained with it).
LEGACY_SAME_POSE_S = 0.3


@dataclass(frozen=True)
class LayerConfig:
    """Settings of the second-layer evidence (:func:`mapquality.layers.second_layer_stats`).

    Attributes:
        same_pose_s: a point built within this many seconds of one of a patch's own points in the
            same spot shares its pose, so it is structure, not a copy. Default 0.05 s: a
            spinning lidar sweeps a spot once per revolution and comes back a revolution
            (>= 0.05 s up to 20 Hz) later with a new pose, which a failed scan match can have got
            wrong (the reason in full at ``second_layer_stats``). Model files written before this
            setting existed load with 0.3 s, what they were trained with.
        sparse_layers: also count a copy as a layer when it is sparse, one point or so per spot,
            but at one offset across the patch (``second_layer_stats``): an airborne flight
            line's points over a roof, a failed match's ghost. Model files written before this
            setting load with False, what they were trained with.
    """

    same_pose_s: float = 0.05
    sparse_layers: bool = True

    def __post_init__(self) -> None:
        if not (isinstance(self.same_pose_s, (int, float)) and 0 <= self.same_pose_s < float("inf")):
            raise ValueError(f"LayerConfig.same_pose_s must be a finite number >= 0, got {self.same_pose_s!r}")


@dataclass(frozen=True)
class PipelineConfig:
    """Everything the two-stage classifier needs, saved inside every model file.

    Attributes:
        segmentation: plane-patch region growing.
        graph: the patch neighbourhood (k closest within radius s).
        crf: learning settings.
        layers: the second-layer evidence (flavour "ours").
        flavour: ``"ours"`` (richer, transformed features) or ``"paper"`` (raw eqs. 5-8 features,
            one edge weight per stage), the latter for comparison with the paper.
    """

    segmentation: SegmentationConfig = field(default_factory=SegmentationConfig)
    graph: GraphConfig = field(default_factory=GraphConfig)
    crf: CrfConfig = field(default_factory=CrfConfig)
    flavour: Flavour = "ours"
    layers: LayerConfig = field(default_factory=LayerConfig)

    def __post_init__(self) -> None:
        if self.flavour not in ("ours", "paper"):
            raise ValueError(f"PipelineConfig.flavour must be 'ours' or 'paper', got {self.flavour!r}")

    def to_dict(self) -> dict[str, Any]:
        """JSON types only (tuples as lists), so a saved model reads back equal."""
        return _json_types(dataclasses.asdict(self))

    def with_sigma(self, sigma_m: float | None) -> PipelineConfig:
        """These settings with the sensor's range noise ``sigma_m`` (metres) given to the
        segmentation (and so to the features); unchanged when ``sigma_m`` is None."""
        if sigma_m is None:
            return self
        return dataclasses.replace(self, segmentation=dataclasses.replace(self.segmentation, sigma_m=sigma_m))

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> PipelineConfig:
        """Inverse of :meth:`to_dict`; unknown keys are an error (a model from a newer version)."""
        try:
            return cls(
                segmentation=_build(SegmentationConfig, data.get("segmentation", {})),
                graph=_build(GraphConfig, data.get("graph", {})),
                # a file from before stage1_signs existed was trained without them
                crf=_build(CrfConfig, {"stage1_signs": False, **data.get("crf", {})}),
                flavour=data.get("flavour", "ours"),
                # a file from before the setting existed was trained with the old value
                layers=_build(LayerConfig, {"sparse_layers": False,
                                            **data.get("layers", {"same_pose_s": LEGACY_SAME_POSE_S})}),
            )
        except (TypeError, ValueError) as exc:
            raise ModelFormatError(f"model config is invalid: {exc}") from exc


def _json_types(v: Any) -> Any:
    if isinstance(v, dict):
        return {k: _json_types(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_json_types(x) for x in v]
    return v


def _build(cls: type, data: dict[str, Any]) -> Any:
    if not isinstance(data, dict):
        raise ValueError(f"{cls.__name__} must be a JSON object, found {type(data).__name__}")
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ValueError(f"{cls.__name__} has unknown settings {unknown} (expected some of {sorted(names)})")
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name in data:
            v = data[f.name]
            kwargs[f.name] = tuple(v) if isinstance(v, list) else v
    return cls(**kwargs)
