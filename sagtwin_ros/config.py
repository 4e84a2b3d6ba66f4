"""Locating and loading the project's YAML configuration files.

The defaults ship as YAML files in ``config/`` (in a source checkout, beside the package) and are
installed to ``share/sagtwin_ros/config`` by ``setup.py`` (ament_python / colcon). The lookup
order is:

1. the directory named by the environment variable ``SAGTWIN_CONFIG_DIR``;
2. ``<checkout>/config`` next to the ``sagtwin_ros`` package;
3. ``<prefix>/share/sagtwin_ros/config`` found through the ament index.

Every loader raises :class:`~sagtwin_ros.errors.SagtwinError` with a one-line message on a
missing, unreadable or malformed file.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import yaml

from sagtwin_ros.errors import SagtwinError, printable

PACKAGE = "sagtwin_ros"


def config_dir() -> Path:
    """Return the directory that holds the default configuration files."""
    env = os.environ.get("SAGTWIN_CONFIG_DIR")
    if env:
        path = Path(env)
        if not path.is_dir():
            raise SagtwinError(f"SAGTWIN_CONFIG_DIR={env} is not a directory")
        return path
    checkout = Path(__file__).resolve().parent.parent / "config"
    if checkout.is_dir():
        return checkout
    try:
        from ament_index_python.packages import get_package_share_directory

        share = Path(get_package_share_directory(PACKAGE)) / "config"
        if share.is_dir():
            return share
    except Exception:  # noqa: BLE001 - ament index absent or package not installed
        pass
    raise SagtwinError(
        "cannot find the sagtwin_ros config directory; set SAGTWIN_CONFIG_DIR to the 'config' folder"
    )


def default_config_path(name: str) -> Path:
    """Return the path of a default config file, e.g. ``default_config_path("prepare.yaml")``."""
    return config_dir() / name


def load_yaml(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Load a YAML mapping from ``path``, with one-line errors for every failure."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise SagtwinError(f"{p}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise SagtwinError(f"{p}: cannot read: {exc}") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        problem = getattr(exc, "problem", None) or (str(exc).splitlines() or ["unreadable"])[0]
        raise SagtwinError(f"{p}: malformed YAML{where}: {printable(problem, 120)}") from None
    except RecursionError:
        raise SagtwinError(f"{p}: malformed YAML: nested too deeply") from None
    if data is None:
        return {}
    if not isinstance(data, Mapping):
        raise SagtwinError(f"{p}: expected a YAML mapping at the top level, got {type(data).__name__}")
    return dict(data)


def load_config(name: str, path: str | os.PathLike[str] | None = None) -> dict[str, Any]:
    """Load config file ``path`` if given, else the default file ``name`` from :func:`config_dir`."""
    return load_yaml(path if path is not None else default_config_path(name))


def require(mapping: Mapping[str, Any], key: str, kind: type | tuple[type, ...], where: str) -> Any:
    """Return ``mapping[key]`` checked against ``kind``; a one-line error names ``where.key``."""
    if key not in mapping:
        raise SagtwinError(f"{where}: missing key '{key}'")
    value = mapping[key]
    if kind is float and isinstance(value, int) and not isinstance(value, bool):
        try:
            value = float(value)
        except OverflowError:
            raise SagtwinError(f"{where}.{key}: number too large") from None
    if not isinstance(value, kind) or (isinstance(value, bool) and kind is not bool):
        want = kind.__name__ if isinstance(kind, type) else "/".join(k.__name__ for k in kind)
        raise SagtwinError(f"{where}.{key}: expected {want}, got {printable(repr(value), 60)}")
    return value


def number(value: Any, where: str) -> float:
    """``value`` (a parsed YAML scalar) as a finite float; a one-line error naming ``where`` for
    another type (booleans too), an integer too large for a float, NaN or infinity."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise SagtwinError(f"{where}: expected a number, got {printable(repr(value), 60)}")
    try:
        out = float(value)
    except OverflowError:
        raise SagtwinError(f"{where}: number too large") from None
    if not math.isfinite(out):
        raise SagtwinError(f"{where}: expected a finite number, got {value!r}")
    return out


def whole(value: Any) -> int:
    """A parsed YAML scalar as a whole number (an int, or a float with an integral value); TypeError
    for a boolean or a non-number, ValueError/OverflowError for a fraction, NaN or infinity."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise TypeError(f"expected a whole number, got {type(value).__name__}")
    out = int(value)
    if out != value:
        raise ValueError("not a whole number")
    return out


def finite(value: Any) -> float:
    """A parsed YAML scalar as a finite float (a numeric string as well, as ``float`` parses it);
    TypeError for a boolean, ValueError/OverflowError for NaN, infinity or a huge integer."""
    if isinstance(value, bool):
        raise TypeError("expected a number, got bool")
    out = float(value)
    if not math.isfinite(out):
        raise ValueError("not finite")
    return out


def keys_text(keys: Iterable[Any]) -> str:
    """Mapping keys of any type, sorted and comma-separated, for a one-line message."""
    return ", ".join(printable(k, 40) for k in sorted(keys, key=str))


def number_key(
    mapping: Any, key: str, where: str, default: float | None = None, *, minimum: float | None = None
) -> float:
    """Return ``mapping[key]`` as a finite float, or ``default`` when the key is absent.

    ``mapping`` may be ``None`` (an absent section: every key takes its default). Without a default
    a missing key is a one-line error naming ``where.key``; so is a non-number, a non-finite value
    or (with ``minimum``) a value below ``minimum``.
    """
    if mapping is not None and not isinstance(mapping, Mapping):
        raise SagtwinError(f"{where}: expected a mapping, got {mapping!r}")
    if mapping is None or key not in mapping or mapping[key] is None:
        if default is None:
            raise SagtwinError(f"{where}: missing key '{key}'")
        return float(default)
    num = number(mapping[key], f"{where}.{key}")
    if minimum is not None and num < minimum:
        raise SagtwinError(f"{where}.{key}: must be >= {minimum:g}, got {num:g}")
    return num
