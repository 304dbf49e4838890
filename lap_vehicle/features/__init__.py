"""Feature builder shared by training and the runtime (see docs/features.md)."""
from .builder import (
    FEATURE_SHAPES,
    FEATURE_SPEC_VERSION,
    FUTURE_STEPS,
    MODEL_INPUT_KEYS,
    NEIGHBOR_IDS_KEY,
    NUM_PREDICTED,
    TARGET_SHAPES,
    LaneCache,
    build_features,
    build_targets,
)
from .padding import SLOT_GROUPS, cut_trailing_padding, occupied_slots
from .snapshot import SceneSnapshot

__all__ = [
    "FEATURE_SHAPES",
    "FEATURE_SPEC_VERSION",
    "FUTURE_STEPS",
    "MODEL_INPUT_KEYS",
    "NEIGHBOR_IDS_KEY",
    "NUM_PREDICTED",
    "SLOT_GROUPS",
    "TARGET_SHAPES",
    "LaneCache",
    "SceneSnapshot",
    "build_features",
    "build_targets",
    "cut_trailing_padding",
    "occupied_slots",
]
