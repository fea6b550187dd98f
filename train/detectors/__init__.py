"""Detector architectures behind one interface, looked up by the model config's ``architecture`` name.

Gaussian YOLOv3 (``gaussian-yolov3``, the default) is built in, registered
when the registry is first used (not on import: its modules import the
interface from here). Another architecture is a
:class:`~fusion_train.detectors.base.Detector` subclass, listed in
:func:`_built_in` or passed to :func:`register` at run time; model configs,
checkpoints and exports then name it in their ``architecture`` field.
"""

from __future__ import annotations

from fusion_train.config import ModelConfig
from fusion_train.detectors.base import Detector
from torch import nn

from fusion_data.errors import ConfigError

#: The architecture of model configs, checkpoints and exports that do not name one.
DEFAULT_ARCHITECTURE = "gaussian-yolov3"

_REGISTRY: dict[str, Detector] = {}


def _built_in() -> list[Detector]:
    """The architectures this package ships, the default first (imported here, on first use of the registry:
    their modules import the interface from this package)."""
    from fusion_train.detectors.gaussian_yolov3 import GaussianYOLOv3Detector

    return [GaussianYOLOv3Detector()]


def _registry() -> dict[str, Detector]:
    """The entries, the built-in ones first."""
    if DEFAULT_ARCHITECTURE not in _REGISTRY:
        added = dict(_REGISTRY)
        _REGISTRY.clear()
        _REGISTRY.update({d.name: d for d in _built_in()})
        _REGISTRY.update(added)
    return _REGISTRY


def register(detector: Detector) -> Detector:
    """Make ``detector`` available under its name (a second entry of the same name replaces the first)."""
    _registry()[detector.name] = detector
    return detector


def unregister(name: str) -> None:
    """Remove an entry (for entries registered for a while, such as in tests); the default stays."""
    if name != DEFAULT_ARCHITECTURE:
        _registry().pop(name, None)


def architectures() -> tuple[str, ...]:
    """The registered names, the default first."""
    return tuple(_registry())


def get_detector(name: str) -> Detector:
    """The entry of an architecture.

    Raises:
        ConfigError: no such architecture is registered.
    """
    registry = _registry()
    try:
        return registry[name]
    except KeyError as err:
        raise ConfigError(f"architecture {name!r}: expected one of {', '.join(registry)}") from err


def detector_of(model: nn.Module) -> Detector:
    """The entry that built ``model`` (by its config's architecture)."""
    config = model.config
    assert isinstance(config, ModelConfig), "a registry model keeps its ModelConfig as .config"
    return get_detector(config.architecture)
