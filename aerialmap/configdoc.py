"""The reference of every configuration file's keys (``docs/configuration.md``), generated from the models.

The pydantic models are the single source of truth: a key's type, default and bounds come from its field,
its description from ``Field(description=...)`` or from the model docstring's ``Parameters`` /
``Attributes`` section. ``python scripts/gen_config_doc.py`` rewrites the page; a test fails when it is
out of date.
"""

from __future__ import annotations

import inspect
import re
import typing
from dataclasses import dataclass
from enum import Enum
from pathlib import Path

from pydantic import BaseModel
from pydantic.fields import FieldInfo
from pydantic_core import PydanticUndefined

DOC_PATH = Path("docs") / "configuration.md"


@dataclass(frozen=True)
class Section:
    title: str
    model: type[BaseModel]
    where: str


def _sections() -> list[Section]:
    from .batch.config import JobConfig
    from .classes import ClassList
    from .cost import VehicleProfile
    from .features.ground_config import GroundConfig
    from .pipeline import PipelineConfig
    from .rover.labels import LabelSet
    from .service.settings import ServiceSettings

    return [
        Section("Batch job", JobConfig, "the YAML file of `aerialmap run JOB.yaml` (docs/batch.md)"),
        Section("Pipeline", PipelineConfig,
                "`aerialmap train --config FILE`, `aerialmap evaluate --config FILE`, or `pipeline:` of a job "
                "(inline or a file); stored with every model"),
        Section("Ground model", GroundConfig,
                "`aerialmap evaluate-ground --config FILE`, or `features.ground` of a pipeline (docs/ground.md)"),
        Section("Vehicle profile", VehicleProfile,
                "`aerialmap costmap --vehicle FILE.yaml`, `vehicle:` of a job; shipped: "
                "`aerialmap/configs/vehicles/*.yaml`"),
        Section("Class list", ClassList,
                "`classes:` of a pipeline (a shipped name or a YAML file); shipped: "
                "`aerialmap/configs/classes/*.yaml`"),
        Section("Rover label set", LabelSet,
                "`aerialmap rover ... --labels FILE.yaml`; shipped: `aerialmap/configs/rover/labels_*.yaml`"),
        Section("Planning service", ServiceSettings,
                "`aerialmap serve` (its options set `token`, `workers`, ...) and "
                "`aerialmap.service.create_app(settings=...)` (docs/service.md)"),
    ]


def docstring_entries(model: type) -> dict[str, str]:
    """``name -> description`` from the numpydoc ``Parameters`` / ``Attributes`` section of a docstring."""
    doc = inspect.cleandoc(model.__doc__ or "")
    out: dict[str, str] = {}
    lines = doc.splitlines()
    in_section = False
    names: list[str] = []
    for i, line in enumerate(lines):
        if line.strip() in ("Parameters", "Attributes") and i + 1 < len(lines) and set(lines[i + 1].strip()) == {"-"}:
            in_section = True
            names = []
            continue
        if not in_section or set(line.strip()) == {"-"}:
            continue
        if line and not line.startswith(" "):
            m = re.match(r"^([A-Za-z_][\w, ]*?)\s*:\s*", line)
            if m is None:  # prose after the section ends it
                in_section = False
                continue
            names = [n.strip() for n in m.group(1).split(",")]
            for n in names:
                out[n] = ""
        elif line.strip():
            for n in names:
                out[n] = (out[n] + " " + line.strip()).strip()
    return out


def _type_name(tp) -> str:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if tp is type(None):
        return "null"
    if origin is typing.Literal:
        return " \\| ".join(f'"{a}"' if isinstance(a, str) else str(a) for a in args)
    if origin in (typing.Union, getattr(__import__("types"), "UnionType", None)):
        return " or ".join(_type_name(a) for a in args)
    if origin in (list, tuple, dict):
        inner = ", ".join(_type_name(a) for a in args if a is not Ellipsis)
        name = {list: "list", tuple: "list", dict: "mapping"}[origin]
        return f"{name} of {inner}" if inner else name
    if origin is typing.Annotated:
        return _type_name(args[0])
    if isinstance(tp, type):
        if issubclass(tp, BaseModel):
            return "mapping"
        if issubclass(tp, Enum):
            return " \\| ".join(f'"{m.value}"' for m in tp)
        if issubclass(tp, Path):
            return "path"
        return {"str": "text", "int": "integer", "float": "number", "bool": "true/false"}.get(tp.__name__, tp.__name__)
    return str(tp).replace("typing.", "")


def _default(f: FieldInfo) -> str:
    if f.default_factory is not None:
        try:
            value = f.default_factory()
        except TypeError:
            return ""
        if isinstance(value, BaseModel):
            return "(below)"
        return "`" + _show(value) + "`" if value not in ([], {}, ()) else "empty"
    if f.default is PydanticUndefined:
        return "**required**"
    if f.default == "":
        return "empty"
    return "`" + _show(f.default) + "`"


def _show(value) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (tuple, list)):
        return "[" + ", ".join(_show(v) for v in value) + "]"
    if isinstance(value, Enum):
        return str(value.value)
    if isinstance(value, Path):
        return str(value)
    return str(value)


def _bounds(f: FieldInfo) -> str:
    signs = {"gt": ">", "ge": "≥", "lt": "<", "le": "≤", "min_length": "at least", "max_length": "at most"}
    unit = " characters" if _type_name(f.annotation).startswith("text") else " items"
    parts = []
    for m in f.metadata:
        for attr, sign in signs.items():
            v = getattr(m, attr, None)
            if v is not None:
                parts.append(f"{sign} {v}" + (unit if "length" in attr else ""))
        pattern = getattr(m, "pattern", None)
        if pattern is not None:
            parts.append(f"pattern `{pattern}`".replace("|", "\\|"))
    return ", ".join(parts)


def _nested(tp) -> tuple[type[BaseModel] | None, bool]:
    """The config model a field holds (directly, optionally, or as a list of them) and whether it is a list."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if isinstance(tp, type) and issubclass(tp, BaseModel):
        return tp, False
    if origin is list and args and isinstance(args[0], type) and issubclass(args[0], BaseModel):
        return args[0], True
    if origin in (typing.Union, getattr(__import__("types"), "UnionType", None)):
        for a in args:
            m, many = _nested(a)
            if m is not None:
                return m, many
    return None, False


def _rows(model: type[BaseModel], prefix: str, own: dict[type, str]) -> list[str]:
    """Table rows of a model's keys; nested models are expanded below, or referred to their own section."""
    rows: list[str] = []
    docs = docstring_entries(model)
    later: list[tuple[type[BaseModel], str]] = []
    for name, f in model.model_fields.items():
        key = prefix + name
        desc = _rst(f.description or docs.get(name, "")).replace("|", "\\|").replace("\n", " ")
        bounds = _bounds(f)
        sub, many = _nested(f.annotation)
        default = _default(f)
        if sub is not None and sub in own:
            desc = (desc + " " if desc else "") + f"Keys: section [{own[sub]}](#{_anchor(own[sub])})."
            default = "(see there)" if default == "(below)" else default
        rows.append(f"| `{key}` | {_type_name(f.annotation)} | {default} | {desc}"
                    f"{' (' + bounds + ')' if bounds else ''} |")
        if sub is not None and sub not in own:
            later.append((sub, key + ("[]." if many else ".")))
    for sub, pre in later:
        rows.extend(_rows(sub, pre, own))
    return rows


def _rst(text: str) -> str:
    """reStructuredText roles and double backticks of docstrings as Markdown code."""
    return re.sub(r"``([^`]+)``", r"`\1`", re.sub(r":\w+:`~?([^`]+)`", r"`\1`", text))


def _anchor(title: str) -> str:
    return re.sub(r"[^a-z0-9 -]", "", title.lower()).replace(" ", "-")


def render() -> str:
    """The whole page (Markdown)."""
    out = [
        "# Configuration files",
        "",
        "Every YAML file aerialmap reads is checked against the models below: an unknown key (a typo) is an",
        "error naming the key, as is a value out of its bounds. Nested keys are written with dots",
        "(`features.ground.slope` is `slope:` under `ground:` under `features:`), `[]` marks the items of a",
        "list. Generated from the code by `python scripts/gen_config_doc.py`; do not edit by hand.",
        "",
    ]
    sections = _sections()
    for s in sections:
        own = {o.model: o.title for o in sections if o.model is not s.model}
        summary = _rst(inspect.cleandoc(s.model.__doc__ or "").split("\n\n")[0].replace("\n", " "))
        out += [f"## {s.title}", "", f"{summary} Used by {s.where}.", "",
                "| key | type | default | meaning |", "|---|---|---|---|"]
        out += _rows(s.model, "", own)
        out.append("")
    return "\n".join(out)


def write(root: Path) -> Path:
    path = root / DOC_PATH
    tmp = path.with_suffix(".md.tmp")
    tmp.write_text(render())
    tmp.replace(path)
    return path
