"""Typed, versioned schemas of DynamicVerse data (see docs/schema.md).

Every dataclass validates itself on construction and documents each field (shape, dtype,
units, frame) with a docstring under it; :mod:`dynamicverse.schemas.jsonschema` exports
them as JSON Schema and :mod:`dynamicverse.schemas.arrow` as Arrow schemas.
"""

from dynamicverse.schemas.frame import OPTIONAL_FRAME_FIELDS, Frame
from dynamicverse.schemas.scene import (
    Boxes3D,
    Captions,
    Provenance,
    Quality,
    Scene,
    SceneInfo,
    SceneObject,
    sanitize_scene_id,
)
from dynamicverse.schemas.version import SCHEMA_VERSION, check_readable

__all__ = [
    "OPTIONAL_FRAME_FIELDS",
    "SCHEMA_VERSION",
    "Boxes3D",
    "Captions",
    "Frame",
    "Provenance",
    "Quality",
    "Scene",
    "SceneInfo",
    "SceneObject",
    "check_readable",
    "sanitize_scene_id",
]
