"""Configuration: one pydantic model per stage, composed into `KeyplacesConfig`.

Each stage's model lives beside its code (`keyplaces.slam.config` and so on) and is composed
here. Factories turn a model into constructor arguments; stage classes never read this module.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml
from pydantic import Field, ValidationError

from keyplaces.core.config_base import StrictModel
from keyplaces.core.errors import ConfigError
from keyplaces.datasets.synthetic.config import SyntheticConfig
from keyplaces.loopclosure.config import LoopClosureConfig
from keyplaces.places.config import PlacesConfig
from keyplaces.slam.config import FrontEndConfig
from keyplaces.topics.config import TopicsConfig
from keyplaces.vocab.config import VocabularyConfig


class DatasetConfig(StrictModel):
    """Which part of the input sequence to read."""

    format: str | None = Field(None, description="loader name; detected from the folder layout when unset")
    start: int = Field(0, ge=0, description="first frame to read")
    stride: int = Field(1, ge=1, description="read every stride-th frame")
    limit: int | None = Field(None, ge=0, description="read at most this many frames")
    calibration: str | None = Field(None, description="calibration YAML for loaders without their own (images, "
                                    "video, rosbag without CameraInfo, tum)")
    options: dict[str, Any] = Field(default_factory=dict, description="further loader options by name, e.g. "
                                    "{left_topic: /cam0/image_raw} for rosbag; see each loader's docstring")


class KeyplacesConfig(StrictModel):
    """The whole configuration of a run."""

    seed: int = Field(0, description="seed of every random choice in the run")
    dataset: DatasetConfig = Field(default_factory=DatasetConfig)
    frontend: FrontEndConfig = Field(default_factory=FrontEndConfig)
    vocabulary: VocabularyConfig = Field(default_factory=VocabularyConfig)
    topics: TopicsConfig = Field(default_factory=TopicsConfig)
    places: PlacesConfig = Field(default_factory=PlacesConfig)
    loopclosure: LoopClosureConfig = Field(default_factory=LoopClosureConfig)
    synthetic: SyntheticConfig = Field(default_factory=SyntheticConfig,
                                       description="the synthetic world, used when the data is format \"synthetic\"")


def _format_validation_error(exc: ValidationError, source: str) -> str:
    err = exc.errors()[0]
    key = ".".join(str(p) for p in err["loc"]) or "<root>"
    if err["type"] == "extra_forbidden":
        return f"{source}: unknown config key {key!r}"
    return f"{source}: config key {key!r}: {err['msg']} (got {err.get('input')!r})"


def config_from_dict(data: dict, source: str = "config") -> KeyplacesConfig:
    try:
        return KeyplacesConfig.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(_format_validation_error(exc, source)) from None


def load_config(path: str | Path | None = None, overrides: dict | None = None) -> KeyplacesConfig:
    """Defaults, then the YAML file at `path`, then `overrides` (a nested dict), validated."""
    data: dict = {}
    source = "config"
    if path is not None:
        path = Path(path)
        source = str(path)
        try:
            loaded = yaml.safe_load(path.read_text())
        except FileNotFoundError:
            raise ConfigError(f"{path}: config file not found") from None
        except yaml.YAMLError as exc:
            raise ConfigError(f"{path}: not valid YAML ({exc.__class__.__name__})") from None
        except UnicodeDecodeError as exc:
            raise ConfigError(f"{path}: not a text file (byte {exc.start} is not UTF-8); expected a YAML "
                              "config") from None
        if loaded is None:
            loaded = {}
        if not isinstance(loaded, dict):
            raise ConfigError(f"{path}: expected a mapping of config keys, got {type(loaded).__name__}")
        data = loaded
    if overrides:
        data = _merge(data, overrides)
    return config_from_dict(data, source)


def _merge(base: dict, extra: dict) -> dict:
    out = dict(base)
    for key, value in extra.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value)
        else:
            out[key] = value
    return out


def dump_config(config: KeyplacesConfig) -> str:
    return yaml.safe_dump(config.model_dump(mode="json"), sort_keys=False)
