"""Export the schema dataclasses as JSON Schema (draft 2020-12), with each field's docstring."""

from __future__ import annotations

import dataclasses
import json
import types
import typing

import numpy as np

from dynamicverse.schemas.docfields import field_docs
from dynamicverse.schemas.frame import Frame
from dynamicverse.schemas.scene import Boxes3D, Captions, Provenance, Quality, SceneInfo, SceneObject
from dynamicverse.schemas.version import SCHEMA_VERSION

_CLASSES = (SceneInfo, SceneObject, Boxes3D, Captions, Provenance, Quality, Frame)


def _type_schema(tp) -> dict:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        return {"anyOf": [_type_schema(a) for a in args]}
    if tp is type(None):
        return {"type": "null"}
    if dataclasses.is_dataclass(tp):
        return {"$ref": f"#/$defs/{tp.__name__}"}
    if tp is np.ndarray:
        return {"type": "array", "description": "n-dimensional array (see the field's description for shape and dtype)"}
    if origin in (list, tuple):
        return {"type": "array", "items": _type_schema(args[0]) if args else {}}
    if origin is dict:
        return {"type": "object", "additionalProperties": _type_schema(args[1])}
    simple = {str: "string", int: "integer", float: "number", bool: "boolean"}
    return {"type": simple[tp]}


def class_schema(cls) -> dict:
    """JSON Schema of one dataclass; field descriptions are its attribute docstrings."""
    hints = typing.get_type_hints(cls)
    docs = field_docs(cls)
    props, required = {}, []
    for f in dataclasses.fields(cls):
        props[f.name] = {**_type_schema(hints[f.name]), "description": docs.get(f.name, "")}
        if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            required.append(f.name)
    return {"type": "object", "description": (cls.__doc__ or "").strip(), "properties": props, "required": required}


def json_schema() -> dict:
    """The whole schema: a scene's info at the top, every dataclass under ``$defs``."""
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": f"DynamicVerse scene, schema {SCHEMA_VERSION}",
        "$ref": "#/$defs/SceneInfo",
        "$defs": {cls.__name__: class_schema(cls) for cls in _CLASSES},
    }


def dump_json_schema() -> str:
    """:func:`json_schema` as indented JSON text (what ``docs/schema.json`` holds)."""
    return json.dumps(json_schema(), indent=2, sort_keys=True) + "\n"
