"""YAML in and out, by the YAML 1.2 core schema, with bounds: the one parser of the package.

Every YAML text soc reads — a config file, the ``config_yaml`` an artifact carries — goes
through :func:`load_yaml_text`; every YAML text it writes through :func:`dump_yaml`.

Plain scalars resolve as in the YAML 1.2 core schema (numbers as JSON reads them):

- ``null``, ``Null``, ``NULL``, ``~`` and nothing are null; ``true``/``false`` (also ``True``,
  ``TRUE``, ...) are the only booleans;
- ``[-+]?[0-9]+`` is a decimal integer (``0200`` is 200, ``010`` is 10: no implicit octal),
  ``0o17`` is octal (15), ``0x1F`` hexadecimal (31);
- ``1e-7``, ``1.0e-3``, ``.5``, ``-1e3``, ``0.`` are floats, as are ``.inf``, ``-.inf``, ``.nan``;
- everything else is text: ``1_000``, ``0b101``, ``1:30``, ``2024-01-01``.

One departure, so that no config written for YAML 1.1 changes its meaning in silence: the YAML
1.1 booleans ``yes``/``no``/``on``/``off`` (any of their cases), unquoted, are refused with a
line saying to write ``true``/``false`` (quoted, ``'yes'``, they are text).

Also accepted: merge keys (``<<: *base``, or a list of mappings; the mapping's own keys win, and
of several merged mappings the first wins) and anchors defined again (an alias names the latest).
Refused, each with one line naming where: a key given twice in one mapping, nesting deeper than
:data:`MAX_DEPTH` levels, a document that expands to more than :data:`MAX_NODES` nodes once its
aliases are counted as what they name (a "billion laughs" bomb is refused after reading only
its first few lines' worth of nodes), and an alias inside the node it names.
"""

from __future__ import annotations

import math
import re
from typing import Any

import yaml
from yaml.composer import Composer
from yaml.constructor import SafeConstructor
from yaml.events import AliasEvent, ScalarEvent
from yaml.nodes import MappingNode, ScalarNode, SequenceNode
from yaml.resolver import Resolver

try:  # libyaml's parser (events only: composing stays here, under the bounds), else PyYAML's
    from yaml._yaml import CParser as _Parser
except ImportError:  # pragma: no cover - PyYAML built without libyaml
    from yaml.parser import Parser as _ParserOnly
    from yaml.reader import Reader
    from yaml.scanner import Scanner

    class _Parser(Reader, Scanner, _ParserOnly):  # type: ignore[no-redef]
        def __init__(self, stream: str):
            Reader.__init__(self, stream)
            Scanner.__init__(self)
            _ParserOnly.__init__(self)

from .errors import ConfigError, SocError

__all__ = ["load_yaml_text", "dump_yaml", "MAX_DEPTH", "MAX_NODES", "YAML11_BOOLEANS"]

MAX_DEPTH = 64
"""Deepest nesting accepted (a scalar at the top level is depth 1); a config needs about 5."""

MAX_NODES = 250_000
"""Most nodes a document may expand to, aliases counted as the nodes they name (a list of n
numbers is n + 1 nodes). Parsing takes about 20 us a node with libyaml, 100 us without."""

YAML11_BOOLEANS = frozenset("yes Yes YES no No NO on On ON off Off OFF".split())
"""YAML 1.1's booleans other than true/false: text in YAML 1.2, refused unquoted (module docstring)."""

_NULL = "tag:yaml.org,2002:null"
_BOOL = "tag:yaml.org,2002:bool"
_INT = "tag:yaml.org,2002:int"
_FLOAT = "tag:yaml.org,2002:float"
_STR = "tag:yaml.org,2002:str"
_MERGE = "tag:yaml.org,2002:merge"

_DECIMAL = re.compile(r"[-+]?[0-9]+\Z")
_OCTAL = re.compile(r"0o[0-7]+\Z")
_HEX = re.compile(r"0x[0-9a-fA-F]+\Z")
_NUMBER = re.compile(r"[-+]?(?:\.[0-9]+|[0-9]+(?:\.[0-9]*)?)(?:[eE][-+]?[0-9]+)?\Z")
_INF = re.compile(r"[-+]?\.(?:inf|Inf|INF)\Z")
_NAN = re.compile(r"\.(?:nan|NaN|NAN)\Z")

# The core schema's tag resolution of a plain scalar, in order (the first match wins).
_CORE: tuple[tuple[str, re.Pattern[str]], ...] = (
    (_NULL, re.compile(r"(?:~|null|Null|NULL|)\Z")),
    (_BOOL, re.compile(r"(?:true|True|TRUE|false|False|FALSE)\Z")),
    (_INT, re.compile(f"{_DECIMAL.pattern}|{_OCTAL.pattern}|{_HEX.pattern}")),
    (_FLOAT, re.compile(f"{_NUMBER.pattern}|{_INF.pattern}|{_NAN.pattern}")),
    (_MERGE, re.compile(r"<<\Z")),
)


def core_tag(value: str) -> str:
    """The YAML 1.2 core schema's tag of the plain scalar ``value`` (``<<`` is the merge key)."""
    for tag, pattern in _CORE:
        if pattern.match(value):
            return tag
    return _STR


class _Refused(yaml.YAMLError):
    """A document that is YAML but not one soc accepts; ``mark`` says where."""

    def __init__(self, mark: Any, text: str):
        super().__init__(text)
        self.mark = mark
        self.text = text


class _Loader(Composer, _Parser, SafeConstructor, Resolver):
    """PyYAML's safe loader with the core schema's resolution and constructors, the bounds of
    the module docstring and the refusal of duplicate keys (PyYAML's composer over libyaml's
    parser, so that every node passes :meth:`compose_node`)."""

    def __init__(self, stream: str):
        _Parser.__init__(self, stream)
        Composer.__init__(self)
        SafeConstructor.__init__(self)
        Resolver.__init__(self)
        self._depth = 0
        self._size: dict[int, tuple[int, int]] = {}   # id(node) -> (nodes, depth), aliases expanded
        self._unique: set[int] = set()                # mappings whose own keys were checked

    # --- resolution: YAML 1.2 core schema ---------------------------------------------------

    def resolve(self, kind: Any, value: Any, implicit: Any) -> str:
        if kind is ScalarNode and implicit[0]:
            return core_tag(value)
        return super().resolve(kind, value, (False, False))  # quoted or tagged: str, seq, map

    def compose_scalar_node(self, anchor: Any) -> ScalarNode:
        event = self.peek_event()
        assert isinstance(event, ScalarEvent)
        if event.tag is None and event.implicit[0] and event.value in YAML11_BOOLEANS:
            raise _Refused(event.start_mark, f"{event.value!r} is text in YAML 1.2, not a boolean; write true or "
                                             f"false (or quote it, '{event.value}', for the text)")
        return super().compose_scalar_node(anchor)

    # --- bounds: depth, expanded size, recursive aliases -----------------------------------

    def compose_node(self, parent: Any, index: Any) -> Any:
        if self.check_event(AliasEvent):
            event = self.peek_event()
            node = self.anchors.get(event.anchor)
            if node is not None and id(node) not in self._size:
                raise _Refused(event.start_mark, f"alias *{event.anchor} is inside the node it names "
                                                 "(a recursive structure); a config is a tree")
            node = super().compose_node(parent, index)
            self._bound(node, event.start_mark)
            return node
        event = self.peek_event()
        if event.anchor is not None:
            self.anchors.pop(event.anchor, None)  # YAML 1.2: an anchor may be defined again
        self._depth += 1
        if self._depth > MAX_DEPTH:
            raise _Refused(event.start_mark, f"nested deeper than {MAX_DEPTH} levels")
        try:
            node = super().compose_node(parent, index)
        finally:
            self._depth -= 1
        if isinstance(node, ScalarNode):
            children: list[Any] = []
        elif isinstance(node, SequenceNode):
            children = node.value
        else:
            children = [part for pair in node.value for part in pair]
        sizes = [self._size[id(child)] for child in children]
        self._size[id(node)] = (1 + sum(s[0] for s in sizes), 1 + max((s[1] for s in sizes), default=0))
        self._bound(node, event.start_mark)
        return node

    def _bound(self, node: Any, mark: Any) -> None:
        nodes, depth = self._size[id(node)]
        if depth > MAX_DEPTH:
            raise _Refused(mark, f"nested deeper than {MAX_DEPTH} levels (aliases expanded)")
        if nodes > MAX_NODES:
            raise _Refused(mark, f"expands to more than {MAX_NODES:,} nodes once its aliases are counted as what "
                                 "they name (a YAML bomb?); a config holds far fewer (state-sized data comes from "
                                 "the model)")

    # --- construction: duplicate keys, merge keys, strict core-schema scalars -------------

    def flatten_mapping(self, node: MappingNode) -> None:
        if id(node) not in self._unique:  # its own keys, before merged ones join them
            self._unique.add(id(node))
            seen: set[Any] = set()
            for key_node, _ in node.value:
                if key_node.tag == _MERGE:
                    continue
                key = self.construct_object(key_node, deep=True)
                try:
                    twice = key in seen
                    seen.add(key)
                except TypeError:  # unhashable: the constructor refuses it
                    continue
                if twice:
                    raise _Refused(key_node.start_mark, f"key {key!r} is given twice")
        super().flatten_mapping(node)

    def construct_core_int(self, node: ScalarNode) -> int:
        value = self.construct_scalar(node)
        if _DECIMAL.match(value):
            return int(value, 10)
        if _OCTAL.match(value) or _HEX.match(value):
            return int(value[2:], 8 if value[1] == "o" else 16)
        raise _Refused(node.start_mark, f"{value!r} is not an integer (decimal, 0o octal or 0x hexadecimal)")

    def construct_core_float(self, node: ScalarNode) -> float:
        value = self.construct_scalar(node)
        if _NUMBER.match(value):
            return float(value)
        if _INF.match(value):
            return -math.inf if value[0] == "-" else math.inf
        if _NAN.match(value):
            return math.nan
        raise _Refused(node.start_mark, f"{value!r} is not a number")

    def construct_core_bool(self, node: ScalarNode) -> bool:
        value = self.construct_scalar(node)
        if value.lower() not in ("true", "false"):
            raise _Refused(node.start_mark, f"{value!r} is not a boolean; write true or false")
        return value.lower() == "true"


_Loader.add_constructor(_INT, _Loader.construct_core_int)
_Loader.add_constructor(_FLOAT, _Loader.construct_core_float)
_Loader.add_constructor(_BOOL, _Loader.construct_core_bool)
# YAML 1.1 types that the core schema does not have: text, unless tagged (and then refused).
for _tag in ("tag:yaml.org,2002:timestamp", "tag:yaml.org,2002:binary", "tag:yaml.org,2002:set",
             "tag:yaml.org,2002:omap", "tag:yaml.org,2002:pairs", "tag:yaml.org,2002:value"):
    _Loader.add_constructor(_tag, _Loader.construct_undefined)


def load_yaml_text(text: str, source: str, error: type[SocError] = ConfigError) -> Any:
    """Parse one YAML document by the rules of the module docstring.

    Parameters
    ----------
    text : str
        The document.
    source : str
        What it is, for messages: a config file's path, ``"nominal.h5: config_yaml"``.
    error : SocError subclass
        What to raise (a config: ConfigError; YAML inside an artifact: ArtifactError).

    Returns
    -------
    The data (None for an empty document).

    Raises
    ------
    error
        One line: ``<source>: line N: <what is wrong>``, or ``<source>: not valid YAML at line N
        (<the parser's words>)``.
    """
    loader = _Loader(text)
    try:
        return loader.get_single_data()
    except _Refused as err:
        raise error(f"{source}: {_line(err.mark)}: {err.text}") from None
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None) or getattr(err, "context_mark", None)
        if "maximum nesting depth" in str(getattr(err, "problem", "")) and mark is not None:  # libyaml's own bound
            raise error(f"{source}: {_line(mark)}: nested deeper than {MAX_DEPTH} levels") from None
        where = f" at {_line(mark)}" if mark is not None else ""
        words = ", ".join(w for w in (getattr(err, "context", None), getattr(err, "problem", None)) if w)
        raise error(f"{source}: not valid YAML{where}" + (f" ({words})" if words else "")) from None
    except RecursionError:  # the bounds above keep the parser shallow; a last guard all the same
        raise error(f"{source}: nested too deeply to parse") from None
    finally:
        loader.dispose()


def _line(mark: Any) -> str:
    return f"line {mark.line + 1}"


class _Dumper(yaml.SafeDumper):
    """PyYAML's safe dumper that also quotes text the core schema would read as something else
    (``'1e-7'``, ``'0o17'``), so that :func:`load_yaml_text` reads back what was written."""

    def resolve(self, kind: Any, value: Any, implicit: Any) -> str:
        tag = super().resolve(kind, value, implicit)
        if kind is ScalarNode and implicit[0] and tag == _STR and (core_tag(value) != _STR or value in YAML11_BOOLEANS):
            return core_tag(value) if core_tag(value) != _STR else _BOOL
        return tag


def dump_yaml(data: Any) -> str:
    """``data`` (plain: dicts, lists, str, int, float, bool, None) as block YAML, keys in their order.

    The same text as ``yaml.safe_dump(data, sort_keys=False)`` except that text which YAML 1.2
    would read as a number is quoted.
    """
    return yaml.dump(data, Dumper=_Dumper, sort_keys=False)
