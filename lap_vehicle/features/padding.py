"""Cut the trailing padded slots off a scene's features before inference.

`build_features` fills each slot group (neighbours, static objects, lanes, route lanes) nearest
first and pads the rest of its fixed size. The networks mask padded slots, and their encoders work
per slot (the polyline mixers mix within a slot; the transformers attend across slots under the
mask), so a slot that is padding in every field changes no output. Cutting the trailing ones saves
their compute: on 145 validation scenes (`data/val2k`) the groups held on average 11 of 32
neighbours, 39 of 70 lanes, 1 of 5 static objects and 8 of 25 route lanes.

The cut is a slice, a numpy view: no data is copied and nothing is gathered or reordered. Padded
slots between occupied ones (none that build_features makes) are kept; only the tail goes. The
feature spec's shapes stay the contract: an artifact is exported, checked and documented at them,
and `PlannerArtifact` only cuts for an artifact whose outputs it has checked do not change
(lap_vehicle/planner_artifact.py).
"""
from __future__ import annotations

from typing import Mapping

import numpy as np

from .builder import NUM_PREDICTED

# group: (the mask whose True slots are occupied, every key sliced with it along its first axis)
SLOT_GROUPS: dict[str, tuple[str, tuple[str, ...]]] = {
    "neighbors": ("neighbor_agents_mask", ("neighbor_agents_past", "neighbor_agents_mask")),
    "static_objects": ("static_objects_mask", ("static_objects", "static_objects_mask")),
    "lanes": ("lanes_mask", ("lanes", "lanes_mask", "lanes_speed_limit", "lanes_has_speed_limit")),
    "route_lanes": ("route_lanes_mask", ("route_lanes", "route_lanes_mask")),
}


def occupied_slots(features: Mapping[str, np.ndarray], min_neighbors: int = NUM_PREDICTED) -> dict[str, int]:
    """Per group, how many leading slots to keep: up to the last occupied one, at least the minimum.

    A neighbour slot is occupied if any of its history steps is valid. The planners predict the
    first `min_neighbors` neighbour slots (M) whether they hold an agent or not, so those always
    stay. Every other group keeps at least one slot, so no tensor is ever empty.
    """
    keep = {}
    for group, (mask_key, _) in SLOT_GROUPS.items():
        mask = np.asarray(features[mask_key])
        occupied = mask.reshape(mask.shape[0], -1).any(axis=1)
        last = np.flatnonzero(occupied)
        count = int(last[-1]) + 1 if last.size else 0
        floor = min_neighbors if group == "neighbors" else 1
        keep[group] = min(mask.shape[0], max(count, floor))
    return keep


def cut_trailing_padding(features: Mapping[str, np.ndarray], min_neighbors: int = NUM_PREDICTED) -> dict:
    """The features with each slot group's trailing padded slots sliced off (views, not copies).

    Keys outside the slot groups (the ego state, the neighbour ids) pass through unchanged.
    """
    keep = occupied_slots(features, min_neighbors)
    cut = dict(features)
    for group, (_, keys) in SLOT_GROUPS.items():
        for key in keys:
            cut[key] = features[key][: keep[group]]
    return cut
