"""mapquality: where a 3D point-cloud map is wrong, and why.

The public API is re-exported here. Imports are lazy (PEP 562) so that ``mapquality --help`` and
``import mapquality`` stay instant; type checkers see the explicit imports below.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

_EXPORTS: dict[str, str] = {
    "PointMap": "mapquality.pointmap",
    "Trajectory": "mapquality.pointmap",
    "PatchSet": "mapquality.patches",
    "build_patches": "mapquality.patches",
    "Label": "mapquality.labels",
    "LABEL_COLORS": "mapquality.labels",
    "MapQualityError": "mapquality.errors",
    "MapFormatError": "mapquality.errors",
    "EmptyMapError": "mapquality.errors",
    "MissingTimeError": "mapquality.errors",
    "ModelFormatError": "mapquality.errors",
    "NotFittedError": "mapquality.errors",
    "TrainingDataError": "mapquality.errors",
    "read_map": "mapquality.io",
    "write_map": "mapquality.io",
    "write_ply": "mapquality.io",
    "read_trajectory": "mapquality.io",
    "synthesize": "mapquality.synth",
    "SegmentationConfig": "mapquality.segmentation",
    "segment": "mapquality.segmentation",
    "GraphConfig": "mapquality.graph",
    "build_graph": "mapquality.graph",
    "BinaryCRF": "mapquality.crf",
    "CrfConfig": "mapquality.config",
    "PipelineConfig": "mapquality.config",
    "MapQualityModel": "mapquality.pipeline",
    "PreparedMap": "mapquality.pipeline",
    "Prediction": "mapquality.pipeline",
    "prepare": "mapquality.pipeline",
    "classify_map": "mapquality.pipeline",
    "evaluate_map": "mapquality.pipeline",
    "default_model_path": "mapquality.pipeline",
    "scores": "mapquality.evaluation",
}

__all__ = sorted(_EXPORTS) + ["__version__"]


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'mapquality' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


if TYPE_CHECKING:  # pragma: no cover
    from mapquality.config import CrfConfig as CrfConfig
    from mapquality.config import PipelineConfig as PipelineConfig
    from mapquality.crf import BinaryCRF as BinaryCRF
    from mapquality.errors import EmptyMapError as EmptyMapError
    from mapquality.errors import MapFormatError as MapFormatError
    from mapquality.errors import MapQualityError as MapQualityError
    from mapquality.errors import MissingTimeError as MissingTimeError
    from mapquality.errors import ModelFormatError as ModelFormatError
    from mapquality.errors import NotFittedError as NotFittedError
    from mapquality.errors import TrainingDataError as TrainingDataError
    from mapquality.evaluation import scores as scores
    from mapquality.graph import GraphConfig as GraphConfig
    from mapquality.graph import build_graph as build_graph
    from mapquality.io import read_map as read_map
    from mapquality.io import read_trajectory as read_trajectory
    from mapquality.io import write_map as write_map
    from mapquality.io import write_ply as write_ply
    from mapquality.labels import LABEL_COLORS as LABEL_COLORS
    from mapquality.labels import Label as Label
    from mapquality.patches import PatchSet as PatchSet
    from mapquality.patches import build_patches as build_patches
    from mapquality.pipeline import MapQualityModel as MapQualityModel
    from mapquality.pipeline import Prediction as Prediction
    from mapquality.pipeline import PreparedMap as PreparedMap
    from mapquality.pipeline import classify_map as classify_map
    from mapquality.pipeline import default_model_path as default_model_path
    from mapquality.pipeline import evaluate_map as evaluate_map
    from mapquality.pipeline import prepare as prepare
    from mapquality.pointmap import PointMap as PointMap
    from mapquality.pointmap import Trajectory as Trajectory
    from mapquality.segmentation import SegmentationConfig as SegmentationConfig
    from mapquality.segmentation import segment as segment
    from mapquality.synth import synthesize as synthesize
