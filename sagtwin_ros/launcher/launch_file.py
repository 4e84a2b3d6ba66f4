"""A ROS-free reader of the subset of the ROS 2 XML launch format that sagtwin uses.

The same file runs unchanged under ``ros2 launch`` on a full ROS 2 install; this module only
understands a strict subset of it and rejects everything else with a one-line
:class:`~sagtwin_ros.errors.SagtwinError` that names ``file:line``.

Supported elements and attributes (all ROS 2 ``launch_xml`` / ``launch_ros`` syntax):

``<launch>``
    The root. Children: ``arg``, ``let``, ``group``, ``push-ros-namespace``, ``node``.
``<arg name default description>`` with optional ``<choice value=.../>`` children
    Declares a launch argument. A value given by the caller wins over ``default``; an argument
    without ``default`` is required.
``<let name value>``
    Sets a launch configuration (a variable readable with ``$(var name)``).
``<group scoped="true|false">``
    Scopes ``let``/``arg`` values and pushed namespaces (``scoped`` defaults to true). ROS 2
    groups have no ``ns`` attribute: namespace a group with ``<push-ros-namespace>``.
``<push-ros-namespace namespace=...>`` (also spelled ``push_ros_namespace``)
    Prefixes the namespace of the nodes that follow in the enclosing group.
``<node pkg exec name namespace output respawn respawn_delay on_exit>``
    ``output`` is ``screen``, ``log`` (default, as in ROS 2) or ``both``; ``on_exit`` may only be
    ``shutdown``. Children: ``<param name value [value-sep]/>`` (nestable to build dotted names),
    ``<param from="file.yaml"/>`` and ``<remap from to/>``. A relative ``from`` path is relative
    to the current directory, as in ROS 2: prefer ``$(dirname)/...`` or
    ``$(find-pkg-share pkg)/...``. Inline parameters override the files, whatever their order.

Every action element also takes ``if`` / ``unless``; their value, after substitution, must be
``true``/``false``/``1``/``0`` (any case), as in ROS 2.

Substitutions, following the ROS 2 grammar (arguments separated by spaces, quoted with ``'`` or
``"``, ``\\`` escapes the next character): ``$(var name [default])``, ``$(env NAME [default])``,
``$(optenv NAME [default])``, ``$(find-pkg-share pkg)``, ``$(find-pkg-prefix pkg)``,
``$(dirname)``, ``$(filename)``, ``$(equals a b)``, ``$(not-equals a b)`` and ``$(eval expr)``.
``$(eval ...)`` is NOT Python ``eval``: it accepts literals, comparisons, ``and``/``or``/``not``,
``x if c else y``, numeric arithmetic and ``float()``/``int()``/``str()``-like calls only, e.g.
``if="$(eval &quot;'$(var mode)' == 'tracking'&quot;)"``.

``$(find-pkg-share sagtwin_ros)`` resolves to the source checkout (the directory holding the
``sagtwin_ros`` package and its ``package.xml``) when running from one, so edits to ``config/``
and ``launch/`` take effect without reinstalling; otherwise, like every other package, to
``<prefix>/share/<pkg>`` for the first prefix in ``AMENT_PREFIX_PATH`` whose ament index lists it.

Parameter values are typed as ROS 2 launch types them (YAML rules on the substituted text:
``1`` int, ``1.0`` float, ``true`` bool, ``'1'`` string, ``[1, 2]`` list) and rendered by
:meth:`NodeSpec.ros_args` so that rcl parses them back to the same type.

Why one module of this size: the launch format's parser, its substitutions and its checks are one
grammar; split, each part would need the others' node types.
"""

from __future__ import annotations

import ast
import json
import math
import operator
import os
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from xml.parsers import expat

import yaml

from sagtwin_ros.errors import SagtwinError

PACKAGE = "sagtwin_ros"

#: A parameter value as rcl types it.
ParamValue = bool | int | float | str | list[bool] | list[int] | list[float] | list[str]

OUTPUT_MODES = ("screen", "log", "both")
_NAME_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
_PARAM_NAME_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)*$")
_IDENT_RE = re.compile(r"[A-Za-z][A-Za-z0-9_-]*")
_INT64 = (-(2**63), 2**63 - 1)


# ---------------------------------------------------------------------------------------------
# The result


@dataclass
class NodeSpec:
    """One ``<node>`` of a launch file, with everything substituted and resolved.

    Attributes
    ----------
    package, executable:
        ``pkg`` and ``exec`` of the node.
    name:
        Node name given by ``name=`` (``None``: the node keeps its default name).
    namespace:
        Absolute namespace (``"/"`` when none was given or pushed).
    params_files:
        Absolute paths of ``<param from=.../>`` files, in file order.
    params:
        Inline parameters (dotted names for nested ``<param>``), typed as rcl will type them.
    remaps:
        ``(from, to)`` remapping rules, in file order.
    respawn, respawn_delay_s:
        Restart the node whenever it exits, after ``respawn_delay_s`` seconds.
    shutdown_on_exit:
        ``on_exit="shutdown"``: the whole launch ends when this node exits (or, composed, sets
        ``finished = True``).
    output:
        ``"screen"``, ``"log"`` or ``"both"`` (see :mod:`sagtwin_ros.launcher.supervisor`).
    source:
        ``file:line`` of the ``<node>`` element, for messages.
    """

    package: str
    executable: str
    name: str | None = None
    namespace: str = "/"
    params_files: list[str] = field(default_factory=list)
    params: dict[str, ParamValue] = field(default_factory=dict)
    remaps: list[tuple[str, str]] = field(default_factory=list)
    respawn: bool = False
    respawn_delay_s: float = 0.0
    shutdown_on_exit: bool = False
    output: str = "log"
    source: str = field(default="", compare=False)

    @property
    def label(self) -> str:
        """Short display name: the node name, or the executable when the node has none."""
        return self.name or self.executable

    def ros_args(self) -> list[str]:
        """Return the ``--ros-args ...`` list that gives a node this spec's name and settings.

        Order: ``-r __node:=``, ``-r __ns:=``, ``--params-file`` (file order), ``-p`` (inline
        parameters win over files, as in ROS 2 launch), ``-r from:=to``.
        """
        args = ["--ros-args"]
        if self.name:
            args += ["-r", f"__node:={self.name}"]
        if self.namespace and self.namespace != "/":
            args += ["-r", f"__ns:={self.namespace}"]
        for path in self.params_files:
            args += ["--params-file", path]
        for key, value in self.params.items():
            args += ["-p", f"{key}:={render_param_value(value)}"]
        for src, dst in self.remaps:
            args += ["-r", f"{src}:={dst}"]
        return args


@dataclass(frozen=True)
class LaunchArgument:
    """A declared ``<arg>``: name, default (``None`` when required), description, choices."""

    name: str
    default: str | None
    description: str
    choices: tuple[str, ...] = ()


def render_param_value(value: ParamValue) -> str:
    """Render a parameter value as the YAML text rcl reads back with the same type.

    Strings are always quoted so that ``'1'`` or ``'true'`` stay strings; floats always carry a
    decimal point or exponent so that ``1.0`` stays a double.
    """
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return ".nan"
        if math.isinf(value):
            return ".inf" if value > 0 else "-.inf"
        text = repr(value)
        return text if any(c in text for c in ".e") else text + ".0"
    if isinstance(value, str):
        if any(ord(c) < 0x20 or ord(c) == 0x7F for c in value):
            return json.dumps(value, ensure_ascii=False)
        return "'" + value.replace("'", "''") + "'"
    if isinstance(value, list):
        return "[" + ", ".join(render_param_value(v) for v in value) + "]"
    raise TypeError(f"unsupported parameter value {value!r}")


# ---------------------------------------------------------------------------------------------
# Package lookup


def find_package_share(package: str) -> Path:
    """Share directory of ``package``; for sagtwin_ros in a source checkout, the checkout."""
    if package == PACKAGE:
        checkout = source_checkout()
        if checkout is not None:
            return checkout
    return find_package_prefix(package) / "share" / package


def find_package_prefix(package: str) -> Path:
    """Install prefix of ``package``: the first ``AMENT_PREFIX_PATH`` entry that indexes it."""
    prefixes = [p for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    for prefix in prefixes:
        marker = Path(prefix) / "share" / "ament_index" / "resource_index" / "packages" / package
        if marker.is_file():
            return Path(prefix)
    where = os.pathsep.join(prefixes) if prefixes else "(unset)"
    raise SagtwinError(f"package '{package}' not found in the ament index (AMENT_PREFIX_PATH={where})")


def source_checkout() -> Path | None:
    """The source checkout holding this ``sagtwin_ros`` package, or ``None`` when installed."""
    root = Path(__file__).resolve().parents[2]
    manifest = root / "package.xml"
    try:
        text = manifest.read_text(encoding="utf-8")
    except OSError:
        return None
    return root if f"<name>{PACKAGE}</name>" in text else None


# ---------------------------------------------------------------------------------------------
# XML with line numbers


@dataclass
class _Element:
    tag: str
    attrs: dict[str, str]
    line: int
    children: list[_Element] = field(default_factory=list)


def _read_xml(path: Path) -> _Element:
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise SagtwinError(f"launch file not found: {path}") from None
    except OSError as exc:
        raise SagtwinError(f"cannot read launch file {path}: {exc.strerror or exc}") from None
    parser = expat.ParserCreate()
    stack: list[_Element] = []
    roots: list[_Element] = []

    def start(tag: str, attrs: dict[str, str]) -> None:
        el = _Element(tag, dict(attrs), parser.CurrentLineNumber)
        (stack[-1].children if stack else roots).append(el)
        stack.append(el)

    def end(tag: str) -> None:
        stack.pop()

    parser.StartElementHandler = start
    parser.EndElementHandler = end
    try:
        parser.Parse(data, True)
    except expat.ExpatError as exc:
        raise SagtwinError(f"{path}:{exc.lineno}: invalid XML: {expat.ErrorString(exc.code)}") from None
    return roots[0]


# ---------------------------------------------------------------------------------------------
# Substitutions: parsing

# A template is a list of parts; a part is literal text or a substitution call.


@dataclass
class _Call:
    name: str
    args: list[list[str | _Call]]


_Template = list[str | _Call]


class _SubstParser:
    """Recursive-descent parser for the ROS 2 launch substitution grammar."""

    def __init__(self, text: str) -> None:
        self.text = text
        self.pos = 0

    def error(self, message: str) -> SagtwinError:
        return SagtwinError(f"bad substitution in {self.text!r}: {message}")

    def peek(self, k: int = 0) -> str:
        i = self.pos + k
        return self.text[i] if i < len(self.text) else ""

    def template(self, stop: str = "") -> _Template:
        """Text and substitutions up to (not including) an unescaped char in ``stop``."""
        parts: _Template = []
        buf: list[str] = []
        while self.pos < len(self.text):
            c = self.text[self.pos]
            if c == "\\" and self.pos + 1 < len(self.text):
                buf.append(self.text[self.pos + 1])
                self.pos += 2
            elif c == "$" and self.peek(1) == "(":
                if buf:
                    parts.append("".join(buf))
                    buf = []
                parts.append(self.call())
            elif c in stop:
                break
            else:
                buf.append(c)
                self.pos += 1
        if buf:
            parts.append("".join(buf))
        return parts

    def call(self) -> _Call:
        self.pos += 2  # "$("
        m = _IDENT_RE.match(self.text, self.pos)
        if not m:
            raise self.error(f"expected a substitution name after '$(' at column {self.pos + 1}")
        name = m.group(0)
        self.pos = m.end()
        args: list[_Template] = []
        while True:
            c = self.peek()
            if c == ")":
                self.pos += 1
                return _Call(name, args)
            if c == "":
                raise self.error(f"unclosed '$({name}'")
            if c != " ":
                raise self.error(f"unexpected {c!r} after '$({name}'")
            while self.peek() == " ":
                self.pos += 1
            if self.peek() == ")":
                continue
            args.append(self.argument())

    def argument(self) -> _Template:
        quote = self.peek()
        if quote in ("'", '"'):
            self.pos += 1
            parts = self.template(stop=quote)
            if self.peek() != quote:
                raise self.error(f"unclosed {quote} quote")
            self.pos += 1
            return parts
        parts = self.template(stop=" )'\"(")
        if self.peek() in ("'", '"', "("):
            raise self.error(f"unexpected {self.peek()!r} inside a substitution argument")
        return parts


def _parse_template(text: str) -> _Template:
    return _SubstParser(text).template()


# ---------------------------------------------------------------------------------------------
# Substitutions: safe $(eval ...)

_BINOPS: dict[type, Callable[[Any, Any], Any]] = {
    ast.Add: operator.add,
    ast.Sub: operator.sub,
    ast.Mult: operator.mul,
    ast.Div: operator.truediv,
    ast.FloorDiv: operator.floordiv,
    ast.Mod: operator.mod,
}
_CMPOPS: dict[type, Callable[[Any, Any], bool]] = {
    ast.Eq: operator.eq,
    ast.NotEq: operator.ne,
    ast.Lt: operator.lt,
    ast.LtE: operator.le,
    ast.Gt: operator.gt,
    ast.GtE: operator.ge,
    ast.In: lambda a, b: a in b,
    ast.NotIn: lambda a, b: a not in b,
}


_FUNCS: dict[str, Callable[..., Any]] = {
    "float": float,
    "int": int,
    "str": str,
    "bool": bool,
    "abs": abs,
    "min": min,
    "max": max,
    "round": round,
}


def safe_eval(expression: str) -> str:
    """Evaluate a ``$(eval ...)`` expression without Python ``eval``; return ``str(result)``.

    Allowed: str/number/bool/None literals, tuples and lists of them, comparisons (``==``, ``!=``,
    ``<``, ``<=``, ``>``, ``>=``, ``in``, ``not in``), ``and``/``or``/``not``, ``a if c else b``,
    unary ``-``/``+``, ``+ - * / // %`` between numbers (``+`` also joins two strings) and the
    calls ``float int str bool abs min max round`` on one or two scalars, e.g.
    ``float('$(var hours)')`` to make ``2`` a double parameter.
    """
    try:
        tree = ast.parse(expression.strip(), mode="eval")
    except SyntaxError:
        raise SagtwinError(f"$(eval) cannot parse {expression!r}") from None
    return str(_eval_node(tree.body, expression))


def _eval_node(node: ast.AST, expression: str) -> Any:
    def ev(n: ast.AST) -> Any:
        return _eval_node(n, expression)

    if isinstance(node, ast.Constant) and isinstance(node.value, str | int | float | bool | type(None)):
        return node.value
    if isinstance(node, ast.Tuple | ast.List):
        return tuple(ev(e) for e in node.elts)
    if isinstance(node, ast.BoolOp):
        if isinstance(node.op, ast.And):
            result: Any = True
            for value in node.values:
                result = ev(value)
                if not result:
                    return result
            return result
        result = False
        for value in node.values:
            result = ev(value)
            if result:
                return result
        return result
    if isinstance(node, ast.UnaryOp):
        operand = ev(node.operand)
        if isinstance(node.op, ast.Not):
            return not operand
        if isinstance(node.op, ast.USub | ast.UAdd) and _is_number(operand):
            return -operand if isinstance(node.op, ast.USub) else +operand
    if isinstance(node, ast.Compare):
        left = ev(node.left)
        for op, comparator in zip(node.ops, node.comparators):
            right = ev(comparator)
            fn = _CMPOPS.get(type(op))
            if fn is None:
                break
            try:
                if not fn(left, right):
                    return False
            except TypeError:
                raise SagtwinError(
                    f"$(eval) cannot compare {left!r} and {right!r} in {expression!r}"
                ) from None
            left = right
        else:
            return True
    if (
        isinstance(node, ast.Call)
        and isinstance(node.func, ast.Name)
        and node.func.id in _FUNCS
        and not node.keywords
        and len(node.args) in (1, 2)
    ):
        args = [ev(a) for a in node.args]
        if all(isinstance(a, str | int | float | bool) for a in args):
            try:
                return _FUNCS[node.func.id](*args)
            except (TypeError, ValueError) as exc:
                raise SagtwinError(f"$(eval) {node.func.id}() failed in {expression!r}: {exc}") from None
    if isinstance(node, ast.IfExp):
        return ev(node.body) if ev(node.test) else ev(node.orelse)
    if isinstance(node, ast.BinOp) and type(node.op) in _BINOPS:
        left, right = ev(node.left), ev(node.right)
        numbers = _is_number(left) and _is_number(right)
        strings = isinstance(node.op, ast.Add) and isinstance(left, str) and isinstance(right, str)
        if numbers or strings:
            try:
                return _BINOPS[type(node.op)](left, right)
            except ZeroDivisionError:
                raise SagtwinError(f"$(eval) division by zero in {expression!r}") from None
    snippet = ast.get_source_segment(expression.strip(), node) or type(node).__name__
    raise SagtwinError(
        f"$(eval) only supports literals, comparisons, and/or/not and arithmetic; not {snippet!r} "
        f"in {expression!r}"
    )


def _is_number(x: Any) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool)


# ---------------------------------------------------------------------------------------------
# Substitutions: evaluation


@dataclass
class _Scope:
    vars: dict[str, str]
    namespace: str | None  # pushed ROS namespace, absolute, or None


_BOOL_WORDS = {"true": True, "1": True, "false": False, "0": False}


class _Resolver:
    """Evaluates templates against launch configurations, the environment and the ament index."""

    def __init__(self, path: Path, env: Mapping[str, str]) -> None:
        self.path = path
        self.env = env

    def resolve(self, text: str, scope: _Scope) -> str:
        return self.render(_parse_template(text), scope)

    def render(self, parts: _Template, scope: _Scope) -> str:
        return "".join(p if isinstance(p, str) else self.call(p, scope) for p in parts)

    def call(self, call: _Call, scope: _Scope) -> str:
        args = [self.render(a, scope) for a in call.args]
        name = call.name

        def want(lo: int, hi: int) -> None:
            if not lo <= len(args) <= hi:
                n = str(lo) if lo == hi else f"{lo} or {hi}"
                raise SagtwinError(f"$({name}) takes {n} argument(s), got {len(args)}")

        if name == "var":
            want(1, 2)
            if args[0] in scope.vars:
                return scope.vars[args[0]]
            if len(args) == 2:
                return args[1]
            raise SagtwinError(f"$(var {args[0]}): no launch argument or variable '{args[0]}' is set here")
        if name in ("env", "optenv"):
            want(1, 2)
            if args[0] in self.env:
                return self.env[args[0]]
            if len(args) == 2:
                return args[1]
            if name == "optenv":
                return ""
            raise SagtwinError(f"$(env {args[0]}): environment variable {args[0]} is not set")
        if name == "find-pkg-share":
            want(1, 1)
            return str(find_package_share(args[0]))
        if name == "find-pkg-prefix":
            want(1, 1)
            return str(find_package_prefix(args[0]))
        if name == "dirname":
            want(0, 0)
            return str(self.path.parent)
        if name == "filename":
            want(0, 0)
            return str(self.path)
        if name in ("equals", "not-equals"):
            want(2, 2)
            equal = _launch_equals(args[0], args[1])
            return "true" if equal == (name == "equals") else "false"
        if name == "eval":
            want(1, 1)
            return safe_eval(args[0])
        supported = (
            "var, env, optenv, find-pkg-share, find-pkg-prefix, dirname, filename, equals, not-equals, eval"
        )
        raise SagtwinError(f"unsupported substitution $({name}) (supported: {supported})")

    def condition(self, text: str, scope: _Scope) -> bool:
        value = self.resolve(text, scope).strip().lower()
        if value not in _BOOL_WORDS:
            raise SagtwinError(f"condition {text!r} gave {value!r}; expected true/false/1/0")
        return _BOOL_WORDS[value]


def _launch_equals(left: str, right: str) -> bool:
    """``$(equals)`` semantics of ROS 2 launch: booleans, then numbers (isclose), then text."""
    lb, rb = left.lower(), right.lower()
    if lb in _BOOL_WORDS and rb in _BOOL_WORDS:
        return _BOOL_WORDS[lb] == _BOOL_WORDS[rb]
    try:
        return math.isclose(float(left), float(right))
    except ValueError:
        return left == right


# ---------------------------------------------------------------------------------------------
# Parameter typing


def type_param_value(text: str) -> ParamValue:
    """Type a substituted ``<param value=...>`` text with the YAML rules ROS 2 launch uses."""
    try:
        value = yaml.safe_load(text)
    except yaml.YAMLError:
        return text
    if value is None:
        return text
    if isinstance(value, bool | str):
        return value
    if isinstance(value, int):
        if not _INT64[0] <= value <= _INT64[1]:
            raise SagtwinError(f"integer {value} does not fit in a 64-bit ROS parameter")
        return value
    if isinstance(value, float):
        return value
    if isinstance(value, list):
        return _uniform_list(value, text)
    raise SagtwinError(
        f"parameter value {text!r} is a {type(value).__name__}; ROS parameters are scalars or lists"
    )


def _uniform_list(items: list[Any], text: str) -> ParamValue:
    if not items:
        raise SagtwinError(f"parameter value {text!r} is an empty list, which has no ROS type")
    kinds = {type(x) for x in items}
    if len(kinds) != 1 or not kinds <= {bool, int, float, str}:
        raise SagtwinError(f"parameter list {text!r} mixes types; ROS arrays hold one type")
    return list(items)


# ---------------------------------------------------------------------------------------------
# The launch file walk

_ACTION_ATTRS = {"if", "unless"}
_ALLOWED: dict[str, set[str]] = {
    "launch": set(),
    "arg": {"name", "default", "description"} | _ACTION_ATTRS,
    "choice": {"value"},
    "let": {"name", "value"} | _ACTION_ATTRS,
    "group": {"scoped"} | _ACTION_ATTRS,
    "push-ros-namespace": {"namespace"} | _ACTION_ATTRS,
    "push_ros_namespace": {"namespace"} | _ACTION_ATTRS,
    "node": {"pkg", "exec", "name", "namespace", "output", "respawn", "respawn_delay", "on_exit"}
    | _ACTION_ATTRS,
    "param": {"name", "value", "value-sep", "from"},
    "remap": {"from", "to"},
}
_CHILDREN: dict[str, set[str]] = {
    "launch": {"arg", "let", "group", "push-ros-namespace", "push_ros_namespace", "node"},
    "group": {"arg", "let", "group", "push-ros-namespace", "push_ros_namespace", "node"},
    "arg": {"choice"},
    "node": {"param", "remap"},
    "param": {"param"},
}


class _Walker:
    def __init__(self, path: Path, env: Mapping[str, str]) -> None:
        self.path = path
        self.resolver = _Resolver(path, env)
        self.specs: list[NodeSpec] = []

    def where(self, el: _Element) -> str:
        return f"{self.path}:{el.line}"

    def fail(self, el: _Element, message: str) -> SagtwinError:
        return SagtwinError(f"{self.where(el)}: {message}")

    def check(self, el: _Element) -> None:
        """Reject unknown attributes and children (recursively), before anything is evaluated."""
        allowed = _ALLOWED.get(el.tag)
        if allowed is None:
            raise self.fail(el, f"unsupported element <{el.tag}>")
        for attr in el.attrs:
            if attr not in allowed:
                ok = ", ".join(sorted(allowed)) or "none"
                raise self.fail(el, f"unsupported attribute '{attr}' on <{el.tag}> (supported: {ok})")
        kids = _CHILDREN.get(el.tag, set())
        for child in el.children:
            if child.tag not in kids:
                ok = ", ".join(f"<{k}>" for k in sorted(kids)) or "no children"
                what = "is not allowed" if child.tag in _ALLOWED else "is an unsupported element"
                raise self.fail(child, f"<{child.tag}> {what} inside <{el.tag}> (allowed: {ok})")
            self.check(child)

    def declared(self, el: _Element) -> list[tuple[_Element, str]]:
        found = [(el, el.attrs["name"])] if el.tag == "arg" and "name" in el.attrs else []
        for child in el.children:
            found += self.declared(child)
        return found

    def attr(self, el: _Element, name: str, scope: _Scope, *, required: bool = False) -> str | None:
        if name not in el.attrs:
            if required:
                raise self.fail(el, f"<{el.tag}> needs a '{name}' attribute")
            return None
        try:
            return self.resolver.resolve(el.attrs[name], scope)
        except SagtwinError as exc:
            raise self.fail(el, f"{name}=: {exc}") from None

    def enabled(self, el: _Element, scope: _Scope) -> bool:
        if "if" in el.attrs and "unless" in el.attrs:
            raise self.fail(el, "'if' and 'unless' cannot both be given")
        for key, want in (("if", True), ("unless", False)):
            if key in el.attrs:
                try:
                    return self.resolver.condition(el.attrs[key], scope) == want
                except SagtwinError as exc:
                    raise self.fail(el, f"{key}=: {exc}") from None
        return True

    def block(self, el: _Element, scope: _Scope) -> None:
        for child in el.children:
            if not self.enabled(child, scope):
                continue
            if child.tag == "arg":
                self.arg(child, scope)
            elif child.tag == "let":
                name = self.attr(child, "name", scope, required=True)
                assert name is not None
                scope.vars[name] = self.attr(child, "value", scope, required=True) or ""
            elif child.tag == "group":
                scoped = self.flag(child, "scoped", scope, default=True)
                inner = _Scope(dict(scope.vars), scope.namespace) if scoped else scope
                self.block(child, inner)
            elif child.tag in ("push-ros-namespace", "push_ros_namespace"):
                ns = self.attr(child, "namespace", scope, required=True) or ""
                scope.namespace = self.namespace(child, _join_ns(scope.namespace, ns))
            elif child.tag == "node":
                self.specs.append(self.node(child, scope))

    def arg(self, el: _Element, scope: _Scope) -> None:
        name = el.attrs.get("name")
        if not name:
            raise self.fail(el, "<arg> needs a 'name' attribute")
        if name not in scope.vars:
            default = self.attr(el, "default", scope)
            if default is None:
                raise self.fail(el, f"missing required launch argument '{name}' (pass {name}:=VALUE)")
            scope.vars[name] = default
        choices = [c.attrs.get("value", "") for c in el.children]
        if choices and scope.vars[name] not in choices:
            raise self.fail(
                el, f"launch argument {name}={scope.vars[name]!r} is not one of {', '.join(choices)}"
            )

    def flag(self, el: _Element, name: str, scope: _Scope, *, default: bool) -> bool:
        text = self.attr(el, name, scope)
        if text is None:
            return default
        value = text.strip().lower()
        if value not in _BOOL_WORDS:
            raise self.fail(el, f"{name}={text!r} is not a boolean (true/false)")
        return _BOOL_WORDS[value]

    def namespace(self, el: _Element, ns: str) -> str:
        for token in ns.strip("/").split("/") if ns.strip("/") else []:
            if not _NAME_RE.match(token):
                raise self.fail(el, f"invalid ROS namespace {ns!r}")
        return ns

    def node(self, el: _Element, scope: _Scope) -> NodeSpec:
        pkg = self.attr(el, "pkg", scope, required=True) or ""
        exe = self.attr(el, "exec", scope, required=True) or ""
        if not pkg or not exe:
            raise self.fail(el, "<node> pkg and exec must not be empty")
        name = self.attr(el, "name", scope)
        if name is not None and not _NAME_RE.match(name):
            raise self.fail(el, f"invalid ROS node name {name!r}")
        ns_attr = self.attr(el, "namespace", scope)
        ns = _join_ns(scope.namespace, ns_attr) if ns_attr else (scope.namespace or "/")
        output = self.attr(el, "output", scope) or "log"
        if output not in OUTPUT_MODES:
            raise self.fail(el, f"output={output!r}; expected one of {', '.join(OUTPUT_MODES)}")
        on_exit = self.attr(el, "on_exit", scope)
        if on_exit is not None and on_exit != "shutdown":
            raise self.fail(el, f"on_exit={on_exit!r}; only 'shutdown' is supported")
        delay_text = self.attr(el, "respawn_delay", scope)
        try:
            delay = float(delay_text) if delay_text is not None else 0.0
        except ValueError:
            raise self.fail(el, f"respawn_delay={delay_text!r} is not a number") from None
        if not delay >= 0 or math.isinf(delay):
            raise self.fail(el, f"respawn_delay={delay_text!r} must be a finite number >= 0")
        spec = NodeSpec(
            package=pkg,
            executable=exe,
            name=name,
            namespace=self.namespace(el, ns),
            respawn=self.flag(el, "respawn", scope, default=False),
            respawn_delay_s=delay,
            shutdown_on_exit=on_exit == "shutdown",
            output=output,
            source=self.where(el),
        )
        for child in el.children:
            if child.tag == "remap":
                src = self.attr(child, "from", scope, required=True) or ""
                dst = self.attr(child, "to", scope, required=True) or ""
                if not src or not dst:
                    raise self.fail(child, "<remap> from and to must not be empty")
                spec.remaps.append((src, dst))
            elif "from" in child.attrs:
                if set(child.attrs) != {"from"} or child.children:
                    raise self.fail(child, "<param from=...> takes no other attribute and no children")
                spec.params_files.append(self.params_file(child, scope))
            else:
                self.param(child, scope, "", spec.params)
        return spec

    def params_file(self, el: _Element, scope: _Scope) -> str:
        text = self.attr(el, "from", scope, required=True) or ""
        path = Path(text).expanduser().resolve()
        try:
            data = yaml.safe_load(path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise self.fail(el, f"parameters file not found: {path}") from None
        except OSError as exc:
            raise self.fail(el, f"cannot read parameters file {path}: {exc.strerror or exc}") from None
        except yaml.YAMLError as exc:
            mark = getattr(exc, "problem_mark", None)
            at = f":{mark.line + 1}" if mark is not None else ""
            raise self.fail(el, f"parameters file {path}{at} is not valid YAML") from None
        if not _has_ros_parameters(data):
            raise self.fail(el, f"parameters file {path} must map node names to {{ros__parameters: {{...}}}}")
        return str(path)

    def param(self, el: _Element, scope: _Scope, prefix: str, out: dict[str, ParamValue]) -> None:
        name = self.attr(el, "name", scope, required=True) or ""
        full = f"{prefix}{name}"
        if not _PARAM_NAME_RE.match(full):
            raise self.fail(el, f"invalid parameter name {full!r}")
        if el.children:
            if "value" in el.attrs or "value-sep" in el.attrs:
                raise self.fail(el, "<param> with nested <param> takes no value")
            for child in el.children:
                if "from" in child.attrs:
                    raise self.fail(child, "<param from=...> cannot be nested")
                self.param(child, scope, full + ".", out)
            return
        text = self.attr(el, "value", scope, required=True)
        assert text is not None
        sep = self.attr(el, "value-sep", scope)
        try:
            if sep:
                items = [type_param_value(item) for item in text.split(sep)]
                out[full] = _uniform_list(items, text)
            else:
                out[full] = type_param_value(text)
        except SagtwinError as exc:
            raise self.fail(el, f"parameter '{full}': {exc}") from None


def _has_ros_parameters(data: Any) -> bool:
    """True if a loaded params file has a ``ros__parameters`` mapping under some node key."""
    if not isinstance(data, dict):
        return False
    return any(
        (key == "ros__parameters" and isinstance(value, dict)) or _has_ros_parameters(value)
        for key, value in data.items()
    )


def _join_ns(base: str | None, ns: str) -> str:
    """ROS 2 namespace prefixing: absolute ``ns`` wins, relative ``ns`` goes under ``base``."""
    ns = ns.strip()
    if ns.startswith("/"):
        joined = ns
    else:
        joined = (base.rstrip("/") if base else "") + "/" + ns
    joined = re.sub(r"/+", "/", joined)
    return joined.rstrip("/") or "/"


# ---------------------------------------------------------------------------------------------
# Public entry points


def parse_launch_file(
    path: str | os.PathLike[str],
    launch_args: Mapping[str, str] | None = None,
    *,
    env: Mapping[str, str] | None = None,
) -> list[NodeSpec]:
    """Read a launch file and return its nodes, with all substitutions resolved.

    Same as ``parse_launch(...)[0]``; see :func:`parse_launch` for the parameters.
    """
    return parse_launch(path, launch_args, env=env)[0]


def parse_launch(
    path: str | os.PathLike[str],
    launch_args: Mapping[str, str] | None = None,
    *,
    env: Mapping[str, str] | None = None,
) -> tuple[list[NodeSpec], dict[str, str]]:
    """Read a launch file; return its nodes and the values of its top-level launch configurations.

    The second item maps every ``<arg>`` and ``<let>`` of the file's top level (not those inside
    a scoped group) to its final, substituted value: what the caller gave or the default.

    Parameters
    ----------
    path:
        The XML launch file.
    launch_args:
        Values for declared ``<arg>``s (``name -> value``), as ``ros2 launch f.xml name:=value``.
        Names that the file does not declare anywhere are an error (a likely typo).
    env:
        Environment for ``$(env ...)`` (default ``os.environ``).

    Raises
    ------
    SagtwinError
        One line, naming ``file:line`` where possible.
    """
    p = Path(path).expanduser().resolve()
    root = _read_xml(p)
    walker = _Walker(p, os.environ if env is None else env)
    if root.tag != "launch":
        raise walker.fail(root, f"the root element must be <launch>, not <{root.tag}>")
    walker.check(root)
    given = dict(launch_args or {})
    declared = {name for _, name in walker.declared(root)}
    unknown = sorted(set(given) - declared)
    if unknown:
        known = ", ".join(sorted(declared)) or "none"
        raise SagtwinError(f"{p}: unknown launch argument(s) {', '.join(unknown)} (declared: {known})")
    scope = _Scope(given, None)
    walker.block(root, scope)
    return walker.specs, dict(scope.vars)


def list_launch_arguments(path: str | os.PathLike[str]) -> list[LaunchArgument]:
    """The ``<arg>`` declarations of a launch file (defaults unsubstituted), for ``--help`` texts."""
    p = Path(path).expanduser().resolve()
    root = _read_xml(p)
    walker = _Walker(p, os.environ)
    if root.tag != "launch":
        raise walker.fail(root, f"the root element must be <launch>, not <{root.tag}>")
    walker.check(root)
    out = []
    for el, name in walker.declared(root):
        choices = tuple(c.attrs.get("value", "") for c in el.children)
        out.append(LaunchArgument(name, el.attrs.get("default"), el.attrs.get("description", ""), choices))
    return out


def parse_launch_arguments(items: list[str]) -> dict[str, str]:
    """Split ``name:=value`` command-line items into a dict (one-line error on a bad item)."""
    out: dict[str, str] = {}
    for item in items:
        name, sep, value = item.partition(":=")
        if not sep or not _NAME_RE.match(name):
            raise SagtwinError(f"launch arguments look like name:=value, got {item!r}")
        out[name] = value
    return out
