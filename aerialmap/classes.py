"""Class lists: names, colours and the ASPRS codes that map onto each class."""

from __future__ import annotations

from functools import cached_property

import numpy as np
from pydantic import Field, field_validator

from .config import StrictModel, find_named_config, load_yaml
from .errors import ConfigError


class ClassDef(StrictModel):
    """One class of a class list.

    Attributes
    ----------
    name : str
        Class name, as vehicle profiles and label files refer to it.
    color : str
        Colour of the class in previews and in the class raster's colour table (``#rrggbb``).
    asprs : list of int
        ASPRS point classification codes that are this class (training with ``--truth asprs``).
    """

    name: str = Field(pattern=r"^[A-Za-z_][A-Za-z0-9_\-]*$")
    color: str = Field(default="#808080", pattern=r"^#[0-9a-fA-F]{6}$")
    asprs: list[int] = Field(default_factory=list)


class NamedClasses:
    """Mixin of class lists (aerial ``ClassList``, rover ``LabelSet``): names, colours, name -> index."""

    name: str
    classes: list

    @property
    def names(self) -> list[str]:
        return [c.name for c in self.classes]

    @property
    def colors(self) -> list[str]:
        return [c.color for c in self.classes]

    def _where(self) -> str:
        return ""

    def index(self, name: str) -> int:
        """Index of a class, or :class:`ConfigError` listing the classes."""
        try:
            return self.names.index(name)
        except ValueError:
            raise ConfigError(f"unknown class '{name}'{self._where()}; classes are: {', '.join(self.names)}") from None


class ClassList(NamedClasses, StrictModel):
    """An ordered class list; a class's index in it is its code in class rasters and models.

    Attributes
    ----------
    name : str
        Name of the list, written into models and class rasters.
    classes : list of ClassDef
        The classes, at least two, in code order.
    """

    name: str = "custom"
    classes: list[ClassDef]

    @field_validator("classes")
    @classmethod
    def _unique(cls, v: list[ClassDef]) -> list[ClassDef]:
        if len(v) < 2:
            raise ValueError("need at least two classes")
        names = [c.name for c in v]
        if len(set(names)) != len(names):
            raise ValueError(f"class names must be unique, got {names}")
        codes = [a for c in v for a in c.asprs]
        if len(set(codes)) != len(codes):
            raise ValueError("an ASPRS code maps to more than one class")
        if any(not 0 <= a <= 255 for a in codes):
            raise ValueError("ASPRS codes must be 0..255")
        return v

    @cached_property
    def asprs_lut(self) -> np.ndarray:
        """Lookup table ASPRS code (0..255) -> class index, -1 for codes not mapped."""
        lut = np.full(256, -1, dtype=np.int16)
        for i, c in enumerate(self.classes):
            for a in c.asprs:
                lut[a] = i
        return lut

    def asprs_code(self, index: int) -> int:
        """The ASPRS code written for a class (its first code; 1 'unclassified' if it has none)."""
        a = self.classes[index].asprs
        return a[0] if a else 1

    @classmethod
    def from_names(cls, names: list[str]) -> ClassList:
        return cls(classes=[ClassDef(name=n) for n in names])


def load_class_list(name_or_path: str = "default") -> ClassList:
    """A class list shipped in configs/classes (``default``, ``asprs``) or read from a YAML file."""
    return load_yaml(find_named_config("classes", name_or_path), ClassList)
