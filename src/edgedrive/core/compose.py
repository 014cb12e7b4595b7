"""Compose ``conf/`` with Hydra into the plain mapping that params.yaml holds."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from edgedrive.core import atomic
from edgedrive.core.config import from_dict
from edgedrive.core.source import REPO_DIR

CONF_DIR = REPO_DIR / "conf"


def compose_params(overrides: list[str] | None = None, conf_dir: Path = CONF_DIR) -> dict[str, Any]:
    """The composed configuration for these Hydra overrides, validated against the dataclasses."""
    with initialize_config_dir(config_dir=str(conf_dir.resolve()), version_base="1.3"):
        cfg = compose(config_name="config", overrides=list(overrides or []))
    data = OmegaConf.to_container(cfg, resolve=True)
    assert isinstance(data, dict)
    from_dict(data)  # fail here, naming the key, rather than in a stage
    return data


def write_params(path: Path, overrides: list[str] | None = None, conf_dir: Path = CONF_DIR) -> dict[str, Any]:
    """Compose and write params.yaml atomically."""
    data = compose_params(overrides, conf_dir)
    atomic.write_text(path, yaml.safe_dump(data, sort_keys=False))
    return data
