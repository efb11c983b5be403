"""Synthetic urban maps with known errors (see :func:`synthesize` and :mod:`.truth` for the rule)."""

from mapquality.synth.config import PRESETS as PRESETS
from mapquality.synth.config import SynthConfig as SynthConfig
from mapquality.synth.config import preset_config as preset_config
from mapquality.synth.generate import SynthRun as SynthRun
from mapquality.synth.generate import simulate as simulate
from mapquality.synth.generate import synthesize as synthesize
from mapquality.synth.truth import truth_labels as truth_labels

__all__ = ["PRESETS", "SynthConfig", "SynthRun", "preset_config", "simulate", "synthesize", "truth_labels"]
