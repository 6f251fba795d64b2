"""Indoor and outdoor profiles: the depth ranges a model is built for and evaluated on (docs/METHOD.md, evaluation)."""
from __future__ import annotations

from dataclasses import asdict, dataclass


@dataclass(frozen=True)
class Profile:
    name: str
    min_depth: float  # the network's output is bounded to [min_depth, max_depth]
    max_depth: float
    max_input_depth: float  # sparse input is clamped here (8 m indoors, 80 m outdoors in the paper's code)
    eval_min: float  # evaluation range on valid ground truth
    eval_max: float
    bottom_crop: int | None = None  # outdoors: evaluate only the bottom rows where lidar exists

    def to_dict(self) -> dict:
        return asdict(self)


PROFILES: dict[str, Profile] = {
    "indoor": Profile("indoor", 0.1, 10.0, 8.0, 0.2, 5.0),
    "outdoor": Profile("outdoor", 0.5, 90.0, 80.0, 0.001, 80.0, bottom_crop=240),
}


def get_profile(name: str) -> Profile:
    try:
        return PROFILES[name]
    except KeyError:
        raise ValueError(f"unknown profile '{name}' (known: {', '.join(PROFILES)})") from None
