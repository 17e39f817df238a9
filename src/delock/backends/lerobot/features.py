"""Match a LeRobotDataset's features to a checkpoint's, as `lerobot-train` does, or say why not.

`lerobot-train` takes the policy's output features from the dataset and keeps the checkpoint's
input features, with `--rename_map` (dataset key → policy key) applied to the data by the
preprocessor's rename step. A real checkpoint names its cameras its own way (pi05_base:
`observation.images.base_0_rgb`, `left_wrist_0_rgb`, `right_wrist_0_rgb`), so a dataset with
other names must be mapped, or the first step fails deep inside the model ("All image features
are missing from the batch"). `match_features` does that matching up front and raises a
`FeatureMismatch` naming the keys on both sides, before any weight loads:

- every rename-map key is a dataset feature, and no two keys land on one name;
- the dataset's cameras (renamed) are among the policy's; a policy camera the dataset lacks is
  fed as a masked empty image by the model (pi0 / pi0.5 / SmolVLA do so), and is reported;
- state and action exist and fit the model's padded sizes (`max_state_dim`, `max_action_dim`);
  the action feature is the dataset's, so a 7-d dataset trains and samples 7-d actions (with the
  checkpoint's 32-d feature it would train on zero padding and the postprocessor would crash).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

IMAGES = "observation.images."
STATE = "observation.state"
ACTION = "action"


@dataclass(frozen=True)
class BaseCheckpoint:
    """What a published base checkpoint's config.json declares (its inputs and outputs)."""

    repo_id: str
    cameras: tuple[str, ...]
    state_dim: int
    action_dim: int


# The published base checkpoints' features (config.json of each hub repo); tests build tiny
# checkpoints with these names and sizes, and `delock lerobot memory` sizes these architectures.
_OPENPI_CAMERAS = tuple(f"{IMAGES}{c}" for c in ("base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb"))
BASE_CHECKPOINTS: dict[str, BaseCheckpoint] = {
    "lerobot-pi05": BaseCheckpoint("lerobot/pi05_base", _OPENPI_CAMERAS, 32, 32),
    "lerobot-pi0": BaseCheckpoint("lerobot/pi0_base", _OPENPI_CAMERAS, 32, 32),
}


class FeatureMismatch(ValueError):
    """The dataset and the policy cannot be matched (names or sizes)."""


@dataclass(frozen=True)
class FeatureMatch:
    """The policy's features for this dataset, and what the matching decided."""

    input_features: dict          # policy key → PolicyFeature (the checkpoint's cameras, the dataset's shapes)
    output_features: dict         # {"action": the dataset's action feature}
    rename_map: dict[str, str]    # dataset key → policy key (what the preprocessor's rename step applies)
    cameras: dict[str, str]       # dataset camera key → policy camera key, for the cameras the dataset has
    padded_cameras: tuple[str, ...]  # policy cameras the dataset lacks (fed as masked empty images)


def _visual(features: Mapping) -> list[str]:
    from lerobot.configs.types import FeatureType

    return [k for k, f in features.items() if f.type is FeatureType.VISUAL]


def check_rename_map(rename_map: Mapping[str, str], dataset_keys: list[str]) -> None:
    unknown = [k for k in rename_map if k not in dataset_keys]
    if unknown:
        raise FeatureMismatch(f"--rename-map names {unknown}, which the dataset does not have; "
                              f"the dataset's features: {dataset_keys}")
    targets = [rename_map.get(k, k) for k in dataset_keys]
    clash = sorted({t for t in targets if targets.count(t) > 1})
    if clash:
        raise FeatureMismatch(f"--rename-map maps two dataset features onto {clash}")


def match_features(policy_config, dataset_features: Mapping[str, dict],
                   rename_map: Mapping[str, str] | None = None) -> FeatureMatch:
    """The input/output features a policy gets for a dataset (`LeRobotDatasetMetadata.features`)."""
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.utils.feature_utils import dataset_to_policy_features

    rename_map = dict(rename_map or {})
    check_rename_map(rename_map, list(dataset_features))
    data = {rename_map.get(k, k): f for k, f in dataset_to_policy_features(dict(dataset_features)).items()}
    inverse = {rename_map.get(k, k): k for k in dataset_features}
    policy_inputs = dict(policy_config.input_features or {})
    policy_cams, data_cams = _visual(policy_inputs), _visual(data)
    if not data_cams:
        raise FeatureMismatch(f"the dataset has no camera (image or video feature); its features: {list(dataset_features)}")
    if not policy_cams:  # a checkpoint that lists no inputs takes the dataset's, as lerobot-train does
        policy_cams = data_cams
    hint = ("map them with --rename-map DATASET_KEY POLICY_KEY …, e.g. --rename-map "
            f"{inverse[data_cams[0]]} {policy_cams[0]}")
    extra = [c for c in data_cams if c not in policy_cams]
    if len(extra) == len(data_cams):
        raise FeatureMismatch(f"none of the dataset's cameras {[inverse[c] for c in data_cams]} is a camera of the "
                              f"policy {policy_cams}; {hint}")
    if extra:
        raise FeatureMismatch(f"the dataset's cameras {[inverse[c] for c in extra]} are not cameras of the policy "
                              f"{policy_cams}: the model would ignore them; {hint}")
    if STATE not in data:
        raise FeatureMismatch(f"the dataset has no {STATE!r} (after renaming); its features: {list(data)}")
    if ACTION not in data or data[ACTION].type is not FeatureType.ACTION:
        raise FeatureMismatch(f"the dataset has no {ACTION!r} feature; its features: {list(dataset_features)}")
    for key, limit in ((STATE, "max_state_dim"), (ACTION, "max_action_dim")):
        size, most = data[key].shape[0], getattr(policy_config, limit, None)
        if len(data[key].shape) != 1:
            raise FeatureMismatch(f"{key} must be a vector, the dataset's has shape {tuple(data[key].shape)}")
        if most is not None and size > most:
            raise FeatureMismatch(f"the dataset's {key} has {size} dimensions, more than the policy's {limit} = {most}")
    inputs = {c: data.get(c, policy_inputs.get(c)) for c in policy_cams}
    inputs[STATE] = PolicyFeature(type=FeatureType.STATE, shape=tuple(data[STATE].shape))
    return FeatureMatch(input_features=inputs, output_features={ACTION: data[ACTION]}, rename_map=rename_map,
                        cameras={inverse[c]: c for c in policy_cams if c in data},
                        padded_cameras=tuple(c for c in policy_cams if c not in data))


def describe(match: FeatureMatch) -> str:
    """Lines for the run's log: which dataset camera feeds which policy camera, sizes, padding."""
    lines = [f"  camera {d} → {p}" for d, p in match.cameras.items()]
    lines += [f"  camera {p}: not in the dataset, fed as a masked empty image" for p in match.padded_cameras]
    lines.append(f"  state {tuple(match.input_features[STATE].shape)}, action {tuple(match.output_features[ACTION].shape)}")
    return "\n".join(lines)
