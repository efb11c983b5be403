"""One error family for everything the library raises on purpose.

Every message says what was expected and what was found, in one line, so the CLI can print it as
is (``mapquality: <message>``) and exit with status 1.
"""

from __future__ import annotations


class MapQualityError(Exception):
    """Base class of every error mapquality raises on purpose."""


class MapFormatError(MapQualityError):
    """A map or trajectory file is missing, unreadable, truncated or not of the expected format."""


class EmptyMapError(MapFormatError):
    """A map holds no (finite) points."""


class MissingTimeError(MapQualityError):
    """A step needs per-point time (stage 2, temporal features) and the map has none."""


class ModelFormatError(MapQualityError):
    """A model JSON file is missing, malformed or of an unsupported format version."""


class NotFittedError(MapQualityError):
    """An estimator was asked to predict before it was fitted."""


class TrainingDataError(MapQualityError):
    """Training labels are missing or insufficient (e.g. only one class present)."""


class LabelStoreError(MapQualityError):
    """A hand-label sidecar is unreadable, belongs to another map, or an edit is invalid."""


class GraphFormatError(MapQualityError):
    """A CRF graph sample (node features, edges, edge features, labels) has the wrong shape or values."""


class ConfigError(MapQualityError, ValueError):
    """A configuration value is out of range or inconsistent (also a ``ValueError``)."""


class FeatureInputError(MapQualityError):
    """Inputs to the patch graph or the feature computation are inconsistent or invalid (array
    shapes, patch ids, a subset with duplicates, a non-positive noise level or time unit)."""


class SegmentationError(MapQualityError):
    """Segmentation cannot proceed on this input (e.g. too few planar cells to estimate sigma)."""
