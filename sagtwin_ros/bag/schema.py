"""Message definitions (``ros2msg`` schema text) and type hashes of ROS 2 interfaces.

ROS-free: the ``.msg`` files are looked up in ``<prefix>/share/<pkg>/msg/<Type>.msg`` for every
prefix of ``AMENT_PREFIX_PATH``, as rosbag2's MCAP storage plugin does through the ament index.

The schema text has the layout rosbag2 writes (and rosbags / Foxglove parse): the root ``.msg``
text, then for each nested type, depth first, dependencies of a file in sorted order, each type
once::

    <root .msg text>
    ================================================================================
    MSG: pkg/Nested
    <Nested .msg text>
"""

from __future__ import annotations

import json
import os
import re
from functools import lru_cache
from pathlib import Path

from sagtwin_ros.errors import SagtwinError

SEPARATOR = "=" * 80
"""The line between two definitions in a ``ros2msg`` schema: exactly 80 ``=``."""

BUILTIN_TYPES = frozenset(
    {
        "bool",
        "byte",
        "char",
        "float32",
        "float64",
        "int8",
        "uint8",
        "int16",
        "uint16",
        "int32",
        "uint32",
        "int64",
        "uint64",
        "string",
        "wstring",
    }
)
"""Primitive field types of the ROS 2 ``.msg`` language (``string<=N`` is bounded ``string``)."""

_NAME = r"[A-Za-z][A-Za-z0-9_]*"
_TYPE_NAME_RE = re.compile(rf"^({_NAME})/(?:(msg)/)?({_NAME})$")
# "pkg/Type", "pkg/msg/Type", "Type", optionally followed by "[]", "[N]" or "[<=N]", or a bounded
# string "string<=N" (possibly also an array of those).
_FIELD_TYPE_RE = re.compile(rf"^(?P<base>(?:{_NAME}/)?(?:msg/)?{_NAME})(?:<=\d+)?(?:\[(?:<=)?\d*\])?$")


def _split_type_name(type_name: str) -> tuple[str, str]:
    """``pkg/msg/Type`` or ``pkg/Type`` -> ``(pkg, Type)``; SagtwinError for anything else."""
    m = _TYPE_NAME_RE.match(type_name.strip())
    if not m:
        raise SagtwinError(
            f"not a message type name: {type_name!r} (expected 'pkg/msg/Type', e.g. 'std_msgs/msg/Header')"
        )
    return m.group(1), m.group(3)


def _prefixes() -> list[Path]:
    """The install prefixes of ``AMENT_PREFIX_PATH``, in order (empty entries dropped)."""
    return [Path(p) for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]


def _find_interface_file(pkg: str, name: str, suffix: str) -> Path:
    """First ``<prefix>/share/<pkg>/msg/<name><suffix>`` over ``AMENT_PREFIX_PATH``."""
    prefixes = _prefixes()
    for prefix in prefixes:
        candidate = prefix / "share" / pkg / "msg" / f"{name}{suffix}"
        if candidate.is_file():
            return candidate
    where = os.pathsep.join(str(p) for p in prefixes) or "<unset>"
    raise SagtwinError(
        f"message type '{pkg}/msg/{name}' not found: no share/{pkg}/msg/{name}{suffix} under "
        f"AMENT_PREFIX_PATH={where} (is the interface package built and installed there?)"
    )


@lru_cache(maxsize=512)
def _read_msg(pkg: str, name: str, prefixes_key: str) -> str:
    """The text of ``pkg/msg/name.msg`` (cached per AMENT_PREFIX_PATH value)."""
    del prefixes_key  # part of the cache key only
    return _find_interface_file(pkg, name, ".msg").read_text(encoding="utf-8")


def msg_dependencies(text: str, package: str) -> list[str]:
    """Nested message types used by the fields of one ``.msg`` text, sorted, as ``pkg/Type``.

    Parameters
    ----------
    text
        Content of a ``.msg`` file: fields ``TYPE NAME [DEFAULT]``, constants ``TYPE NAME=VALUE``,
        comments (``#``) and blank lines.
    package
        Package of the file: a short nested name ``Type`` means ``package/Type`` (except
        ``Header``, which means ``std_msgs/Header`` as in rosidl).
    """
    deps: set[str] = set()
    for raw_line in text.splitlines():
        line = raw_line.strip()
        if not line or line.startswith("#"):
            continue
        field_type = line.split(None, 1)[0]
        m = _FIELD_TYPE_RE.match(field_type)
        if not m:
            raise SagtwinError(f"cannot parse the field type {field_type!r} in line {raw_line.strip()!r}")
        base = m.group("base")
        if base in BUILTIN_TYPES:
            continue
        parts = base.split("/")
        if len(parts) == 1:
            dep = "std_msgs/Header" if base == "Header" else f"{package}/{base}"
        else:
            dep = f"{parts[0]}/{parts[-1]}"
        deps.add(dep)
    return sorted(deps)


def message_definition(type_name: str) -> str:
    """The rosbag2 ``ros2msg`` schema text of a message type, with all nested definitions.

    Parameters
    ----------
    type_name
        ``pkg/msg/Type`` (or ``pkg/Type``), e.g. ``sagtwin_msgs/msg/Forecast``.

    Returns
    -------
    str
        The root ``.msg`` text, then for every nested type (recursively, each once, depth first,
        the dependencies of each file in sorted order) a line of 80 ``=``, a line
        ``MSG: pkg/Type`` and that type's ``.msg`` text.

    Raises
    ------
    SagtwinError
        The type name is malformed, or a ``.msg`` file (of the root or of a nested type) is not
        found under any prefix of ``AMENT_PREFIX_PATH``.
    """
    pkg, name = _split_type_name(type_name)
    key = os.environ.get("AMENT_PREFIX_PATH", "")
    seen: set[str] = {f"{pkg}/{name}"}
    parts: list[str] = []

    def visit(p: str, n: str, depth: int) -> None:
        if depth > 50:
            raise SagtwinError(f"message definition of {type_name} nests more than 50 levels")
        text = _read_msg(p, n, key)
        parts.append(text)
        for dep in msg_dependencies(text, p):
            if dep in seen:
                continue
            seen.add(dep)
            parts.append(f"\n{SEPARATOR}\nMSG: {dep}\n")
            dp, dn = dep.split("/")
            visit(dp, dn, depth + 1)

    visit(pkg, name, 0)
    return "".join(parts)


def type_hash(type_name: str) -> str:
    """The RIHS01 type hash of a message type (``RIHS01_<sha256 hex>``), as rclpy reports it.

    Read from the type description ``<prefix>/share/<pkg>/msg/<Type>.json`` that
    rosidl_generator_type_description installs next to the ``.msg`` file.

    Raises
    ------
    SagtwinError
        The type or its ``.json`` type description is not found, or the file holds no hash.
    """
    pkg, name = _split_type_name(type_name)
    path = _find_interface_file(pkg, name, ".json")
    try:
        hashes = json.loads(path.read_text(encoding="utf-8"))["type_hashes"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise SagtwinError(f"cannot read the type hash of {pkg}/msg/{name} from {path}: {exc}") from None
    wanted = f"{pkg}/msg/{name}"
    for item in hashes:
        if isinstance(item, dict) and item.get("type_name") == wanted:
            return str(item["hash_string"])
    raise SagtwinError(f"{path} holds no type hash for {wanted}")


def normalize_type_name(type_name: str) -> str:
    """``pkg/Type`` or ``pkg/msg/Type`` -> ``pkg/msg/Type`` (SagtwinError if malformed)."""
    pkg, name = _split_type_name(type_name)
    return f"{pkg}/msg/{name}"
