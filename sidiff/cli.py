"""One CLI layer for the recipes: flags derived from the config dataclasses, so a default lives in one
place (the dataclass or the ``envs/*.toml`` it is loaded from) and every recipe exposes the same names.

    ap = argparse.ArgumentParser()
    add_config_args(ap, TaskConfig, group="task")                 # --switch-depth, --max-time, ...
    args = ap.parse_args()
    task = config_from_args(TaskConfig, args, base=load_task_config())

A field ``max_time`` becomes ``--max-time`` (with ``prefix="x-"``: ``--x-max-time``); a bool field ``balanced``
becomes ``--balanced/--no-balanced``; a tuple field takes several values. Flags default to ``None``
("not given"), so the config's own value stays unless a flag overrides it; the help shows that value.
"""

from __future__ import annotations

import argparse
import dataclasses
import types
import typing
from typing import Any

__all__ = ["add_config_args", "config_from_args", "add_common_args", "add_scene_args", "scene_from_args", "scene_info",
           "scene_label", "run_recipe", "positive_int"]

_SIMPLE = (int, float, str)


def _field_type(tp: Any) -> tuple[Any, bool, bool]:
    """``(scalar type, is_tuple, optional)`` of a field annotation, or ``(None, ...)`` when unsupported."""
    optional = False
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        optional = len(args) < len(typing.get_args(tp))
        if len(args) != 1:
            return None, False, optional
        tp = args[0]
        origin = typing.get_origin(tp)
    if origin is tuple:
        args = [a for a in typing.get_args(tp) if a is not Ellipsis]
        return (args[0] if args and args[0] in _SIMPLE else None), True, optional
    if tp is bool or tp in _SIMPLE:
        return tp, False, optional
    return None, False, optional


def add_config_args(parser: argparse.ArgumentParser, cls: type, *, prefix: str = "", exclude: tuple[str, ...] = (),
                    group: str | None = None, base: Any = None) -> None:
    """Add one flag per supported field of the dataclass ``cls`` (not in ``exclude``) to ``parser``.
    ``base``: the instance whose values the help shows (default ``cls()``)."""
    hints = typing.get_type_hints(cls)
    shown = base if base is not None else cls()
    target = parser.add_argument_group(group) if group else parser
    for f in dataclasses.fields(cls):
        if f.name in exclude:
            continue
        tp, is_tuple, _ = _field_type(hints[f.name])
        if tp is None:
            continue
        flag = "--" + (prefix + f.name).replace("_", "-")
        dest = (prefix + f.name).replace("-", "_")
        default = getattr(shown, f.name)
        if tp is bool:
            target.add_argument(flag, dest=dest, action=argparse.BooleanOptionalAction, default=None,
                                help=f"{cls.__name__}.{f.name} (default {default})")
        elif is_tuple:
            target.add_argument(flag, dest=dest, type=tp, nargs="+", default=None, metavar=f.name.upper(),
                                help=f"{cls.__name__}.{f.name} (default {' '.join(map(str, default))})")
        else:
            target.add_argument(flag, dest=dest, type=tp, default=None, metavar=f.name.upper(),
                                help=f"{cls.__name__}.{f.name} (default {default})")


def config_from_args(cls: type, args: argparse.Namespace, *, prefix: str = "", base: Any = None, **extra: Any):
    """``base`` (default ``cls()``) with the fields whose flags were given replaced, and ``extra`` on top; a
    bad value raises the config's own ValueError, which names the field."""
    hints = typing.get_type_hints(cls)
    given: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        dest = (prefix + f.name).replace("-", "_")
        val = getattr(args, dest, None)
        if val is None:
            continue
        _, is_tuple, _ = _field_type(hints[f.name])
        given[f.name] = tuple(val) if is_tuple else val
    given.update(extra)
    return dataclasses.replace(base if base is not None else cls(), **given)


def add_common_args(parser: argparse.ArgumentParser, *, shapes: bool = False, device: bool = True) -> None:
    """The flags every simulating recipe shares: ``--shape`` (repeatable with ``shapes``), ``--clearance``,
    ``--num-envs``, ``--device``, ``--seed``."""
    if shapes:
        parser.add_argument("--shape", action="append", help="shape spec name or file (repeatable; default cuboid)")
    else:
        parser.add_argument("--shape", default="cuboid", help="shape spec name or file (default cuboid)")
    parser.add_argument("--clearance", type=float, default=None, help="hole clearance [m] (default: the spec's)")
    if device:
        parser.add_argument("--device", default="cpu", help="cpu or cuda[:k] (cuda runs MuJoCo Warp; default cpu)")


def add_scene_args(parser: argparse.ArgumentParser) -> None:
    """``--scene PATH`` (a scene TOML in place of the shipped ``envs/scene.toml``) and ``--set
    SECTION.KEY=VALUE`` (repeatable, applied in order on top: :func:`sidiff.config.override_scene`)."""
    group = parser.add_argument_group("scene")
    group.add_argument("--scene", default=None, metavar="PATH",
                       help="scene config TOML (default: the shipped envs/scene.toml; missing keys keep the "
                            "dataclass defaults, docs/physics.md)")
    group.add_argument("--set", dest="scene_set", action="append", default=None, metavar="SECTION.KEY=VALUE",
                       help="override one scene field, VALUE in TOML syntax (repeatable), e.g. --set "
                            "robot.armature=0.03 --set contact.friction=0.5")


def scene_from_args(args: argparse.Namespace):
    """The scene config the flags of :func:`add_scene_args` describe, or ``None`` when neither is given (the
    shipped scene). A bad file or assignment raises ``ValueError`` naming it."""
    from pathlib import Path  # noqa: PLC0415

    from sidiff.config import load_scene_config, override_scene  # noqa: PLC0415

    if args.scene is None and not args.scene_set:
        return None
    if args.scene is not None and not Path(args.scene).is_file():
        raise ValueError(f"--scene {args.scene!r}: no such file")
    cfg = load_scene_config(Path(args.scene) if args.scene is not None else None)
    return override_scene(cfg, args.scene_set or [])


def scene_info(args: argparse.Namespace) -> dict:
    """The flags of :func:`add_scene_args` as a results entry's ``scene``: ``{"file": ..., "set": [...]}``."""
    return {"file": args.scene, "set": list(args.scene_set or [])}


def scene_label(scene: dict | None) -> str:
    """A results entry's ``scene`` (``{"file": ..., "set": [...]}``, as ``evaluate.py`` writes it; ``None``
    for results from before it) in words: the file, default the shipped one, and the overrides."""
    scene = scene or {}
    return (scene.get("file") or "the shipped scene") + "".join(f" with {a}" for a in scene.get("set", []))


def _int_at_least(text: str, low: int, words: str) -> int:
    """Parse ``text`` as an integer >= ``low``, or raise argparse's error naming it as ``words``."""
    try:
        v = int(text)
    except ValueError:
        v = None
    if v is None or v < low:
        raise argparse.ArgumentTypeError(f"expected a {words} integer, got {text!r}") from None
    return v


def positive_int(text: str) -> int:
    """argparse type: an integer >= 1."""
    return _int_at_least(text, 1, "positive")


def non_negative_int(text: str) -> int:
    """argparse type: an integer >= 0."""
    return _int_at_least(text, 0, "non-negative")


def run_recipe(main, argv: list[str] | None = None) -> None:
    """Run a recipe's ``main``: a user error (a ``ValueError`` naming the bad value, as every config, spec,
    buffer and checkpoint check raises) prints as one line, ``<recipe>: error: ...``, and exits 2 as argparse
    does; anything else is a bug and keeps its traceback."""
    import sys  # noqa: PLC0415
    from pathlib import Path  # noqa: PLC0415

    try:
        main(argv)
    except (ValueError, FileNotFoundError) as exc:
        print(f"{Path(sys.argv[0]).name}: error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None
