"""Named parts of a packed float vector: one description of where each part lies, for graphs, numpy and C.

The compiled graphs take and give one flat float64 vector each (service/codegen/symbolic.py). A Layout
names that vector's parts in order, with their sizes (numbers of floats), so that the graph's symbols, the
numpy views of its buffers and a native path's C #defines are all cut from the one description, and no
offset is written by hand twice. Everything here runs once, when a graph or its buffers are made: the views
it gives are plain numpy views, and `cut` is one operator.itemgetter call.
"""

from __future__ import annotations

import keyword
import operator
from collections.abc import Callable, Iterable, Iterator
from types import MappingProxyType

import numpy as np


class Layout:
    """Parts laid end to end in one flat vector, in the order given: (name, size) pairs, where a size is a
    number of floats or a Layout (a nested part, whose own parts are then addressed as "outer.inner").

    layout["name"] and layout.slice("name") give where a part lies; split() cuts a CasADi symbol or
    expression (or any vector) into its named parts, views() a numpy array, cut() either in order;
    vertcat() and concatenate() join parts in order, refusing a part of the wrong size by its name.
    """

    __slots__ = ("label", "names", "sizes", "size", "slices", "cut", "_parts")

    def __init__(self, parts: Iterable[tuple[str, int | Layout]], label: str = "layout"):
        self.label = label
        """What the vector is, for error messages."""
        self._parts: tuple[tuple[str, int | Layout], ...] = tuple(parts)
        sizes, slices, at = {}, {}, 0
        for name, part in self._parts:
            if not isinstance(name, str) or not name or "." in name:
                raise ValueError(f"{label}: a part's name must be a non-empty string without '.', got {name!r}")
            if name in sizes:
                raise ValueError(f"{label}: part {name!r} is given twice")
            size = part.size if isinstance(part, Layout) else operator.index(part)
            if size < 0:
                raise ValueError(f"{label}: part {name!r} must have 0 floats or more, got {size}")
            sizes[name], slices[name] = size, slice(at, at + size)
            at += size
        self.names: tuple[str, ...] = tuple(sizes)
        """The parts' names, in order."""
        self.sizes = MappingProxyType(sizes)
        """Each part's number of floats, by name."""
        self.size: int = at
        """Floats in the whole vector."""
        self.slices = MappingProxyType(slices)
        """Each part's slice of the vector, by name (a mapping read at C speed, for code that cuts per message)."""
        cuts = tuple(slices.values())
        getter = operator.itemgetter(*cuts) if cuts else (lambda vector: ())
        self.cut: Callable = (lambda vector: (vector[cuts[0]],)) if len(cuts) == 1 else getter
        """vector -> its parts in order, as a tuple (views of a numpy array): one C call, unchecked."""

    @classmethod
    def repeat(cls, name: str, part: int | Layout, count: int, label: str | None = None) -> Layout:
        """`count` parts alike, named name[0], name[1], ... (per arm, say)."""
        return cls(((f"{name}[{k}]", part) for k in range(count)), label or name)

    def __iter__(self) -> Iterator[tuple[str, int]]:
        """(name, number of floats) of each part, in order."""
        return iter(self.sizes.items())

    def __contains__(self, path: str) -> bool:
        try:
            self._locate(path)
        except KeyError:
            return False
        return True

    def __getitem__(self, path: str) -> slice:
        """Where the part `path` lies ("outer.inner" for a nested part's own), as a slice of the whole vector
        (a Python call: code that cuts per message reads `slices` instead)."""
        return self.slice(path)

    def __add__(self, other: Layout) -> Layout:
        """This layout's parts, then `other`'s, in one vector."""
        return Layout((*self._parts, *other._parts), self.label)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Layout) and self._parts == other._parts

    def __hash__(self) -> int:
        return hash(self._parts)

    def __repr__(self) -> str:
        return f"Layout({list(self._parts)!r}, label={self.label!r})"

    def _locate(self, path: str) -> tuple[int, int]:
        """(first float, number of floats) of part `path`; KeyError naming it when there is none."""
        name, dot, rest = path.partition(".")
        if name not in self.sizes:
            raise KeyError(f"{self.label} has no part {path!r} (its parts: {', '.join(self.names)})")
        at = self.slices[name].start
        if not dot:
            return at, self.sizes[name]
        inner = self.part(name)
        if inner is None:
            raise KeyError(f"{self.label}: part {name!r} has no parts of its own, so none named {rest!r}")
        offset, size = inner._locate(rest)
        return at + offset, size

    def slice(self, path: str) -> slice:
        """Where part `path` lies in the whole vector ("outer.inner" for a nested part's own)."""
        cut = self.slices.get(path)
        if cut is not None:
            return cut
        at, size = self._locate(path)
        return slice(at, at + size)

    def offset(self, path: str) -> int:
        """Part `path`'s first float in the whole vector."""
        return self._locate(path)[0]

    def size_of(self, path: str) -> int:
        """Part `path`'s number of floats."""
        return self._locate(path)[1]

    def part(self, name: str) -> Layout | None:
        """The Layout of nested part `name`, or None for a part given as a number of floats."""
        for part_name, part in self._parts:
            if part_name == name:
                return part if isinstance(part, Layout) else None
        raise KeyError(f"{self.label} has no part {name!r} (its parts: {', '.join(self.names)})")

    def split(self, vector) -> dict:
        """Each part of `vector` (a CasADi SX or MX column, or a 1-D numpy array: views), by name; ValueError
        when `vector` is not of the layout's size."""
        numel = _numel(vector)
        if numel != self.size or _columns(vector) != 1:
            raise ValueError(f"{self.label}: expected a vector of {self.size} numbers, got shape {_shape(vector)}")
        return {name: vector[cut] for name, cut in self.slices.items()}

    def views(self, flat: np.ndarray) -> dict[str, np.ndarray]:
        """Each part of the 1-D numpy array `flat` as a view of it, by name (made once: writing a view writes
        `flat`); ValueError when `flat` is not of the layout's size."""
        if not isinstance(flat, np.ndarray) or flat.shape != (self.size,):
            raise ValueError(f"{self.label}: expected {self.size} numbers in one dimension, got shape {_shape(flat)}")
        return self.split(flat)

    def sym(self, label: str = "packed", kind=None) -> tuple:
        """A CasADi symbol of the whole vector (SX unless `kind` is casadi.MX) and its parts by name."""
        import casadi as ca

        symbol = (kind or ca.SX).sym(label, self.size)
        return symbol, self.split(symbol)

    def _ordered(self, parts: tuple, named: dict) -> list:
        """The parts in order, given in order or by name (not both), each checked against its size."""
        if parts and named:
            raise TypeError(f"{self.label}: give the parts in order or by name, not both")
        if named:
            unknown = [name for name in named if name not in self.sizes]
            missing = [name for name in self.names if name not in named]
            if unknown or missing:
                raise ValueError(f"{self.label}: " + "; ".join(
                    ([f"no part named {', '.join(map(repr, unknown))}"] if unknown else [])
                    + ([f"missing {', '.join(map(repr, missing))}"] if missing else [])))
            parts = tuple(named[name] for name in self.names)
        if len(parts) != len(self.names):
            raise ValueError(f"{self.label}: expected {len(self.names)} parts ({', '.join(self.names)}), "
                             f"got {len(parts)}")
        for name, value in zip(self.names, parts):
            numel, size = _numel(value), self.sizes[name]
            if numel != size:
                raise ValueError(f"{self.label}: part {name!r} has {numel} numbers (shape {_shape(value)}), "
                                 f"expected {size}")
        return list(parts)

    def vertcat(self, *parts, **named):
        """The parts joined in the layout's order as one CasADi column (casadi.vertcat), given in order or by
        name; ValueError naming a part of the wrong size, or one that is not a column."""
        import casadi as ca

        ordered = self._ordered(parts, named)
        for name, value in zip(self.names, ordered):
            if _numel(value) and _columns(value) != 1:
                raise ValueError(f"{self.label}: part {name!r} must be a column, got shape {_shape(value)}")
        return ca.vertcat(*ordered)

    def concatenate(self, *parts, **named) -> np.ndarray:
        """The parts joined in the layout's order as one float64 numpy vector (each part's numbers row by row,
        numpy's order), given in order or by name; ValueError naming a part of the wrong size."""
        ordered = self._ordered(parts, named)
        if not ordered:
            return np.zeros(0)
        return np.concatenate([np.ravel(np.asarray(value, dtype=float)) for value in ordered])

    def packer(self) -> Callable[..., list[float]]:
        """A function of every part by keyword that returns their values as a list in the layout's order, for a
        layout of one-number parts (the values are not checked). Generated once, with keyword-only parameters:
        binding them builds no dict, so a call costs little more than the list written out by position, and
        much less than a dict of them."""
        if any(size != 1 for size in self.sizes.values()):
            raise ValueError(f"{self.label}: a packer takes one number a part; sizes {dict(self.sizes)}")
        bad = [name for name in self.names if not name.isidentifier() or keyword.iskeyword(name)]
        if bad:
            raise ValueError(f"{self.label}: parts {bad} cannot be keyword arguments")
        names = ", ".join(self.names)
        namespace: dict = {}
        exec(f"def pack(*, {names}):\n    return [{names}]\n", namespace)
        pack = namespace["pack"]
        pack.__qualname__ = pack.__name__ = f"pack_{self.label.replace(' ', '_')}"
        pack.__doc__ = f"The {self.label} as a list, in order: {names}."
        return pack

    def defines(self, prefix: str) -> dict[str, int]:
        """C #define names and values of the layout: {prefix}_N, the whole vector's floats, then for each part
        (nested parts' own after it) {prefix}_{PART}_AT, its first float, and {prefix}_{PART}_N, its floats."""
        out = {f"{prefix}_N": self.size}
        for name, part in self._parts:
            if not name.isidentifier():
                raise ValueError(f"{self.label}: part {name!r} cannot be part of a C name")
            inner = f"{prefix}_{name.upper()}"
            at = self.slices[name].start
            out[f"{inner}_AT"], out[f"{inner}_N"] = at, self.sizes[name]
            if isinstance(part, Layout):
                for key, value in part.defines(inner).items():
                    if key != f"{inner}_N":
                        out[key] = value + at if key.endswith("_AT") else value
        return out


def _numel(value) -> int:
    """Numbers in a CasADi matrix, a numpy array or a Python number."""
    numel = getattr(value, "numel", None)
    return int(numel()) if callable(numel) else int(np.size(value))


def _columns(value) -> int:
    """Columns of a CasADi matrix (1 for anything else: a numpy array must be 1-D where it matters)."""
    size2 = getattr(value, "size2", None)
    if callable(size2):
        return int(size2())
    return 1 if np.ndim(value) <= 1 else int(np.shape(value)[-1])


def _shape(value) -> tuple:
    shape = getattr(value, "shape", None)
    return tuple(shape) if shape is not None else np.shape(value)
