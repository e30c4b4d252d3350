"""
Declarative parameter tables (ROS-free): one table per node, the single source of truth.

A node's parameters are listed once, as ``ParamSpec`` entries of a ``ParamTable``.
From the table come the ROS descriptors and declarations
(``ros_interface.declare_table``), the validation of start values and of every later
change (``ParamTable.check``, used in the on-set callback only), the core's config
(``ParamTable.resolve`` gives the dict a config dataclass is built from) and the
README rows (``ParamTable.readme_rows``).

Coercion is strict, so that a parameters file means what it says: an int is taken for
a FLOAT (a YAML ``2`` for ``2.0``), int lists for FLOAT_LIST; a bool is never a number;
a scalar is never silently a list; NaN and inf are refused for every float; a string
must be one of ``choices`` when they are given.
"""

from dataclasses import dataclass, replace
import enum
import math
import numbers
from typing import (Any, Callable, Dict, Iterator, List, Mapping, Optional, Sequence, Tuple,
                    Union)


class ParamType(enum.Enum):
    """The type of a parameter (the ROS parameter types the nodes use)."""

    BOOL = 'bool'
    INT = 'int'
    FLOAT = 'float'
    STR = 'str'
    BOOL_LIST = 'bool list'
    INT_LIST = 'int list'
    FLOAT_LIST = 'float list'
    STR_LIST = 'str list'

    @property
    def is_list(self) -> bool:
        """Tell whether values of this type are lists."""
        return self.name.endswith('_LIST')

    @property
    def element(self) -> 'ParamType':
        """Return the element type of a list type, or the scalar type itself."""
        return ParamType[self.name[:-len('_LIST')]] if self.is_list else self


@dataclass(frozen=True)
class ParamSpec:
    """
    One parameter: name, type, default, description (with units) and its rules.

    ``range`` is closed and applies to numbers, or to each element of a number list;
    ``choices`` lists the allowed values (of a string, or of each element);
    ``length`` the allowed list lengths (an int or a tuple of them); ``check`` an
    extra rule on the coerced value that returns the reason it is refused, or None.
    A ``default`` of None means the table has none: the node supplies it (see
    ``ParamTable.replace``) before it declares the table.
    """

    name: str
    type: ParamType  # noqa: A003 - the name of the published API
    default: Any
    description: str
    read_only: bool = False
    range: Optional[Tuple[float, float]] = None  # noqa: A003 - as type
    choices: Optional[Tuple[Any, ...]] = None
    length: Optional[Union[int, Tuple[int, ...]]] = None
    check: Optional[Callable[[Any], Optional[str]]] = None

    def lengths(self) -> Optional[Tuple[int, ...]]:
        """Return the allowed list lengths as a tuple, or None for any."""
        if self.length is None:
            return None
        return (self.length,) if isinstance(self.length, int) else tuple(self.length)


class ParamError(ValueError):
    """A parameter value refused at start: ``str()`` is 'parameter <name>: <reason>'."""

    def __init__(self, name: str, reason: str) -> None:
        """Keep the parameter's name and the reason."""
        super().__init__(f'parameter {name}: {reason}')
        self.name = name
        self.reason = reason


def _scalar(t: ParamType, value: Any) -> Tuple[Any, Optional[str]]:
    """Coerce one scalar of type ``t``; return (value, None) or (None, reason)."""
    if t is ParamType.BOOL:
        if isinstance(value, bool):
            return value, None
        return None, f'must be true or false, got {value!r}'
    if t is ParamType.STR:
        if isinstance(value, str):
            return value, None
        return None, f'must be a string, got {value!r}'
    # numbers.Integral / Real take numpy's scalars too; bool (and numpy's bool_, which
    # is not a Number) is refused for every numeric type
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        kind = 'an integer' if t is ParamType.INT else 'a number'
        return None, f'must be {kind}, got {value!r}'
    if t is ParamType.INT:
        if isinstance(value, numbers.Integral):
            return int(value), None
        return None, f'must be an integer, got {value!r}'
    v = float(value)
    if not math.isfinite(v):
        return None, f'must be finite, got {value!r}'
    return v, None


def _fmt(value: Any) -> str:
    """Format a value as a parameters file would spell it."""
    if value is None:
        return '(node)'
    if isinstance(value, bool):
        return 'true' if value else 'false'
    if isinstance(value, str):
        return repr(value)
    if isinstance(value, float):
        return f'{value:g}' if value != int(value) or abs(value) >= 1e6 else f'{value:.1f}'
    if isinstance(value, (list, tuple)):
        return '[' + ', '.join(_fmt(v) for v in value) + ']'
    return str(value)


class ParamTable:
    """The parameters of one node, in declaration order."""

    def __init__(self, specs: Sequence[ParamSpec]) -> None:
        """Keep the specs; names must be unique and the defaults must pass the checks."""
        self._specs: Dict[str, ParamSpec] = {}
        for spec in specs:
            if spec.name in self._specs:
                raise ValueError(f'parameter {spec.name} listed twice')
            self._specs[spec.name] = spec
        for spec in specs:
            if spec.default is not None:
                _, reason = self.check(spec.name, spec.default)
                if reason:
                    raise ValueError(f'default of parameter {spec.name}: {reason}')

    def __iter__(self) -> Iterator[ParamSpec]:
        """Iterate over the specs in order."""
        return iter(self._specs.values())

    def __getitem__(self, name: str) -> ParamSpec:
        """Return the spec of ``name``."""
        return self._specs[name]

    def __contains__(self, name: object) -> bool:
        """Tell whether ``name`` is a parameter of this table."""
        return name in self._specs

    def __len__(self) -> int:
        """Return the number of parameters."""
        return len(self._specs)

    def names(self) -> List[str]:
        """Return the parameter names in order."""
        return list(self._specs)

    def replace(self, name: str, **changes: Any) -> 'ParamTable':
        """Return a copy with one spec's fields changed (a node's robot-sized default)."""
        specs = [replace(s, **changes) if s.name == name else s for s in self]
        if name not in self:
            raise KeyError(name)
        return ParamTable(specs)

    def defaults(self) -> Dict[str, Any]:
        """Return name -> default (lists as lists)."""
        return {s.name: list(s.default) if isinstance(s.default, tuple) else s.default
                for s in self}

    def check(self, name: str, value: Any) -> Tuple[Any, Optional[str]]:
        """
        Coerce and check one value.

        Returns
        -------
        value
            The coerced value (float for FLOAT, list for lists), None when refused.
        reason : str or None
            Why it is refused; None when it is accepted.

        """
        spec = self._specs.get(name)
        if spec is None:
            return None, 'unknown parameter'
        t = spec.type
        if t.is_list:
            if isinstance(value, (str, bytes)) or not hasattr(value, '__len__') or \
                    getattr(value, 'ndim', 1) == 0:
                return None, f'must be a list ({t.value}), got the scalar {value!r}'
            out = []
            for i, element in enumerate(value):
                v, reason = _scalar(t.element, element)
                if reason:
                    return None, f'entry {i} {reason}'
                out.append(v)
            lengths = spec.lengths()
            if lengths is not None and len(out) not in lengths:
                allowed = ' or '.join(str(n) for n in lengths)
                return None, f'must have {allowed} entries, got {len(out)}'
            elements = out
            coerced: Any = out
        else:
            coerced, reason = _scalar(t, value)
            if reason:
                return None, reason
            elements = [coerced]
        for v in elements:
            if spec.range is not None and t.element in (ParamType.INT, ParamType.FLOAT):
                lo, hi = spec.range
                if not lo <= v <= hi:
                    return None, f'must lie in [{_fmt(lo)}, {_fmt(hi)}], got {_fmt(v)}'
            if spec.choices is not None and v not in spec.choices:
                options = ', '.join(_fmt(c) for c in spec.choices)
                return None, f'must be one of {options}, got {_fmt(v)}'
        if spec.check is not None:
            reason = spec.check(coerced)
            if reason:
                return None, reason
        return coerced, None

    def resolve(self, values: Mapping[str, Any], partial: bool = False) -> Dict[str, Any]:
        """
        Return the defaults overlaid with ``values``, each coerced and checked.

        With ``partial``, only the names in ``values`` are returned (a change).

        Raises
        ------
        ParamError
            Naming the first unknown or refused parameter. A spec without a default
            that is not given is left out of the result.

        """
        for name in values:
            if name not in self._specs:
                raise ParamError(name, 'unknown parameter')
        out: Dict[str, Any] = {}
        for spec in self:
            if spec.name in values:
                value = values[spec.name]
            elif partial:
                continue
            else:
                value = spec.default
            if value is None:
                continue   # no default in the table: the caller's (a node's) to give
            coerced, reason = self.check(spec.name, value)
            if reason:
                raise ParamError(spec.name, reason)
            out[spec.name] = coerced
        return out

    def readme_rows(self) -> List[str]:
        """Return one Markdown table row per parameter: name, default, description (| escaped)."""
        rows = []
        for spec in self:
            notes = []
            if spec.read_only:
                notes.append('read-only')
            if spec.range is not None:
                notes.append(f'range [{_fmt(spec.range[0])}, {_fmt(spec.range[1])}]')
            if spec.choices is not None:
                notes.append('one of ' + ', '.join(_fmt(c) for c in spec.choices))
            lengths = spec.lengths()
            if lengths is not None:
                notes.append(' or '.join(str(n) for n in lengths) + ' entries')
            text = spec.description + (f' ({"; ".join(notes)})' if notes else '')
            text = text.replace('|', '\\|')   # a Markdown cell: |x| is not a column
            rows.append(f'| `{spec.name}` | {_fmt(spec.default)} | {text} |')
        return rows
