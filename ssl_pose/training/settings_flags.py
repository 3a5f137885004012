"""The train command's settings flags and dotted overrides, derived from the TrainSettings fields.

Every leaf field of ``ssl_pose.training.settings`` carries its flag name, help text, choices and
range (``settings.setting``); this module walks them to

- define the absl flags (:func:`define_flags`) and read a TrainSettings back from them
  (:func:`settings_from_flags`);
- list the flag names (:func:`flag_names`);
- parse and apply overrides ``section.field=value`` (:func:`parse_overrides`,
  :func:`apply_overrides`), as TF Model Garden's ``--params_override``, e.g.
  ``vat.epsilon=0.1,loop.iterations=200``; list values in brackets: ``data.joints=[Tip1,Tip2]``,
  ``data.input_size=[64,80]``; ``None`` for an optional field's "unset";
- turn typed overrides ``(path, value)`` into train-command flags (:func:`to_flags`), for the
  profiles and table runs of ``ssl_pose.reproduction``.

Flag types follow the field types: bool -> DEFINE_bool, int -> DEFINE_integer, float ->
DEFINE_float, str -> DEFINE_enum when the field has choices (else DEFINE_string; ``method`` is a
string flag whose value ``settings.validate`` checks), a tuple of strings -> DEFINE_list, a
fixed-length tuple -> one flag per element (``data.input_size``: --input_height, --input_width).
"""
from __future__ import annotations

import difflib
import os
from typing import Any, Iterable

from absl import flags

from ssl_pose.training import settings as S

PARAMS_OVERRIDE = "params_override"
ALLOW_CHANGES = "allow_changes"
NONE_TEXT = "None"  # not "none": that is an augmentation policy (data.augment=none)
BOOL_TEXTS = {"true": True, "false": False, "1": True, "0": False}


def settable_leaves() -> tuple[S.Leaf, ...]:
    """The leaf fields a user sets (every one but those the train command records itself)."""
    return tuple(leaf for leaf in S.leaves() if not leaf.meta.get("recorded"))


def flag_leaves() -> tuple[S.Leaf, ...]:
    """The leaf fields that have a train flag."""
    return tuple(leaf for leaf in S.leaves() if leaf.flags)


def flag_names() -> tuple[str, ...]:
    """Every settings flag name of the train command, in definition order."""
    return tuple(name for leaf in flag_leaves() for name in leaf.flags)


def _define(leaf: S.Leaf, flag_values: flags.FlagValues) -> None:
    base, _ = S.value_type(leaf.hint)
    default, helps = leaf.field.default, leaf.meta["help"]
    choices = leaf.meta.get("choices")
    if len(leaf.flags) > 1:  # a fixed-length tuple of ints: one flag per element
        defaults = default or (None,) * len(leaf.flags)
        for name, item, help_text in zip(leaf.flags, defaults, helps):
            flags.DEFINE_integer(name, item, help_text, flag_values=flag_values)
        return
    (name,) = leaf.flags
    if base is bool:
        flags.DEFINE_bool(name, default, helps, flag_values=flag_values)
    elif base is int:
        flags.DEFINE_integer(name, default, helps, flag_values=flag_values)
    elif base is float:
        flags.DEFINE_float(name, default, helps, flag_values=flag_values)
    elif base is str and choices is not None and leaf.meta.get("enum_flag"):
        flags.DEFINE_enum(name, default, list(choices), helps, flag_values=flag_values)
    elif base is str:
        flags.DEFINE_string(name, default, helps, flag_values=flag_values)
    else:  # tuple[str, ...]
        flags.DEFINE_list(name, None if default is None else list(default), helps,
                          flag_values=flag_values)


def define_flags(flag_values: flags.FlagValues = flags.FLAGS) -> None:
    """Defines every settings flag, ``--params_override`` and ``--allow_changes`` (the names
    ``ssl_pose.training.resume.check_resume`` takes) in ``flag_values``."""
    for leaf in flag_leaves():
        _define(leaf, flag_values)
    flags.DEFINE_string(
        PARAMS_OVERRIDE, None, "Comma-separated settings overrides section.field=value, e.g. "
        "vat.epsilon=0.1,loop.iterations=200 (fields: ssl_pose/training/settings.py; lists in "
        "brackets: data.joints=[Tip1,Tip2]); a field set here must not also be set by its flag.",
        flag_values=flag_values)
    flags.DEFINE_list(
        ALLOW_CHANGES, [], "Resuming: the settings (dotted names, e.g. "
        "optimizer.learning_rate,loop.seed) that may differ from the run's settings.json, "
        "each of which must; settings.json records the change at the step resumed from.",
        flag_values=flag_values)


def _flag_value(leaf: S.Leaf, flag_values: flags.FlagValues):
    """The field value the parsed flags of ``leaf`` give."""
    values = [flag_values[name].value for name in leaf.flags]
    if len(values) > 1:
        if any(v is None for v in values) and any(v is not None for v in values):
            raise ValueError(f"give all of {', '.join('--' + n for n in leaf.flags)}, or none")
        return None if values[0] is None else tuple(values)
    (value,) = values
    if isinstance(value, list):
        return tuple(value) if value else None
    return value


def _absolute(leaf: S.Leaf, value):
    return os.path.abspath(value) if leaf.meta.get("path") and value else value


def settings_from_flags(flag_values: flags.FlagValues = flags.FLAGS) -> S.TrainSettings:
    """The (unresolved) TrainSettings of parsed flags with ``--params_override`` applied;
    ValueError naming the flag or override at fault (an override of a field whose flag is also
    given is one)."""
    values = {leaf.path: _absolute(leaf, _flag_value(leaf, flag_values))
              for leaf in flag_leaves()}
    overrides = parse_overrides(flag_values[PARAMS_OVERRIDE].value or "")
    by_path = {leaf.path: leaf for leaf in S.leaves()}
    for path, _ in overrides:
        given = [n for n in by_path[path].flags if flag_values[n].present]
        if given:
            raise ValueError(f"--{PARAMS_OVERRIDE} sets {path}, and so does "
                             f"{', '.join('--' + n for n in given)}: give one of them")
    return apply_overrides(build(values), overrides)


def build(values: dict[str, Any]) -> S.TrainSettings:
    """A TrainSettings of ``{path: value}`` (fields not named keep their defaults)."""
    sections: dict[str, dict] = {name: {} for name in S.SECTIONS}
    top = {}
    for path, value in values.items():
        section, _, name = path.rpartition(".")
        (sections[section] if section else top)[name] = value
    return S.TrainSettings(**top, **{name: cls(**sections[name])
                                     for name, cls in S.SECTIONS.items()})


def _leaf(path: str) -> S.Leaf:
    """The settable leaf called ``path``; ValueError naming it and the close matches."""
    leaves = {leaf.path: leaf for leaf in settable_leaves()}
    if path in leaves:
        return leaves[path]
    by_flag = {name: leaf.path for leaf in leaves.values() for name in leaf.flags}
    close = difflib.get_close_matches(path, list(leaves), n=3, cutoff=0.6)
    if path in by_flag:
        close = [by_flag[path]] + [c for c in close if c != by_flag[path]]
    hint = f"; did you mean {', '.join(close)}?" if close else \
        "; the fields are in ssl_pose/training/settings.py"
    raise ValueError(f"unknown setting {path!r}{hint}")


def check_overrides(pairs: Iterable[tuple[str, Any]]) -> tuple[tuple[str, Any], ...]:
    """``pairs`` as a tuple after checking each ``(path, value)`` against its field (name, type,
    choices, range); ValueError naming the first one at fault. Values are not converted."""
    pairs = tuple(pairs)
    for path, value in pairs:
        S.check_field(_leaf(path), value)
    paths = [path for path, _ in pairs]
    repeated = sorted({p for p in paths if paths.count(p) > 1})
    if repeated:
        raise ValueError(f"settings {repeated} are given more than once")
    return pairs


def _split(text: str) -> list[str]:
    """``text`` split at the commas outside brackets."""
    parts, depth, current = [], 0, ""
    for char in text:
        depth += {"[": 1, "]": -1}.get(char, 0)
        if char == "," and depth == 0:
            parts.append(current)
            current = ""
        else:
            current += char
    return [p.strip() for p in parts + [current] if p.strip()]


def _parse_item(base: type, text: str, path: str):
    if base is str:
        return text
    if base is bool:
        if text.lower() not in BOOL_TEXTS:
            raise ValueError(f"{path}={text!r}: expected true or false")
        return BOOL_TEXTS[text.lower()]
    try:
        return base(text)
    except ValueError:
        raise ValueError(f"{path}={text!r}: expected {base.__name__}") from None


def parse_value(leaf: S.Leaf, text: str):
    """The typed value of an override's text for ``leaf`` (not yet range-checked)."""
    base, optional = S.value_type(leaf.hint)
    if optional and text == NONE_TEXT:
        return None
    args = getattr(base, "__args__", None)
    if args is None:
        return _absolute(leaf, _parse_item(base, text, leaf.path))
    if not (text.startswith("[") and text.endswith("]")):
        raise ValueError(f"{leaf.path}={text!r}: expected a list in brackets, e.g. [a,b]")
    return tuple(_parse_item(args[0], item.strip(), leaf.path)
                 for item in text[1:-1].split(",") if item.strip())


def parse_overrides(text: str) -> tuple[tuple[str, Any], ...]:
    """Checked ``(path, value)`` pairs of ``"section.field=value,..."``; ValueError naming an
    unknown field (with the close matches), a malformed item or a bad value."""
    pairs = []
    for item in _split(text):
        path, sep, value = item.partition("=")
        if not sep:
            raise ValueError(f"--{PARAMS_OVERRIDE} item {item!r}: expected section.field=value")
        leaf = _leaf(path.strip())
        pairs.append((leaf.path, parse_value(leaf, value.strip())))
    return check_overrides(pairs)


def apply_overrides(settings: S.TrainSettings, pairs) -> S.TrainSettings:
    """``settings`` with the checked ``(path, value)`` pairs replacing its fields."""
    values = {leaf.path: S.leaf_value(settings, leaf) for leaf in S.leaves()}
    values.update(check_overrides(pairs))
    return build(values)


def to_flags(pairs: Iterable[tuple[str, Any]]) -> dict[str, Any]:
    """Train-command flags ``{name: value}`` of checked ``(path, value)`` pairs, in their
    order (a tuple field with one flag per element gives those flags); ValueError for a field
    without a flag."""
    out: dict[str, Any] = {}
    for path, value in check_overrides(pairs):
        leaf = _leaf(path)
        if not leaf.flags:
            raise ValueError(f"setting {path!r} has no train flag")
        if len(leaf.flags) > 1:
            if value is None:
                raise ValueError(f"setting {path!r} needs a value for each of its flags")
            out.update(zip(leaf.flags, value))
        else:
            out[leaf.flags[0]] = value
    return out


def flags_of(path: str) -> tuple[str, ...]:
    """The train flags of field ``path``, e.g. ("vat_epsilon",) for "vat.epsilon"; ValueError
    naming an unknown field."""
    return _leaf(path).flags


def flag_of(path: str) -> str:
    """The train flag of the one-flag field ``path``."""
    (name,) = flags_of(path)
    return name
