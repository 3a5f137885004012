"""Resuming a run: the settings asked for against the ones its settings.json records.

A run directory with a checkpoint holds a run to resume. Its settings.json records the settings
of the steps done so far and the changes made at earlier resumptions
(``ssl_pose.run_dir.read_settings``). :func:`check_resume` compares them with the resolved
settings of the new call, before anything is written, and refuses (ValueError, one line naming
each difference as ``name (--flag): old -> new`` and what to do) unless every difference is

- a free setting (``settings.FREE_ON_RESUME``: logging, summary and checkpoint intervals, the
  checkpoints kept), which changes neither what the steps done so far mean nor what later
  steps compute;
- ``loop.iterations`` while neither the recorded nor the new learning-rate schedule depends on
  it (``schedules.schedule_uses_iterations``; a constant learning rate, or a decay of fixed
  ``decay_steps``, gives every step the same rate whatever the iterations);
- named in ``allow_changes`` (the train command's ``--allow_changes``): a deliberate change
  from the step resumed from on. A named setting must be a known field and must differ, so that
  the record never claims a change that did not happen.

A change that decides what the checkpoint holds is refused even when named
(``settings.FIXED_ON_RESUME``, the ``model`` section, ``loop.precision`` to or from
mixed_float16, ``optimizer.weight_average_decay`` to or from None): the checkpoint of the old
value cannot be restored into the new run, so the message says to train a new run instead.

Folder paths (fields with ``path`` metadata, e.g. ``data.data_root``) compare as absolute
paths. Every difference, free or allowed, is recorded at the step resumed from
(:meth:`Resume.records`), so settings.json never claims its current value for the steps before
a change. The architecture is checked before, by ``checkpointing.check_model_dir``.
"""
from __future__ import annotations

import dataclasses
import json
import os
from typing import Any, Iterable

import tensorflow as tf

from ssl_pose.run_dir import SETTINGS_FILE, read_settings
from ssl_pose.training import settings as S
from ssl_pose.training.schedules import schedule_uses_iterations

_DOC = "README.md, 'Training'"
NOT_RECORDED = "(not recorded)"


class SettingsChangedError(ValueError):
    """A resumed run asked for settings its settings.json does not record, beyond those
    allowed (or an allowed one that did not change)."""


@dataclasses.dataclass(frozen=True)
class Change:
    """One setting that differs from the record: dotted ``path``, ``old`` (recorded) and
    ``new`` value, both in their JSON form (lists for tuples)."""

    path: str
    old: Any
    new: Any

    def record(self, step: int) -> dict:
        """The settings.json entry of this change made at ``step``."""
        return {"step": step, "setting": self.path, "old": self.old, "new": self.new}


@dataclasses.dataclass(frozen=True)
class Resume:
    """What :func:`check_resume` found: the run's latest ``checkpoint`` prefix (None: a new
    run), the ``history`` of changes its settings.json records, and the accepted
    ``changes`` of this call."""

    checkpoint: str | None = None
    history: tuple[dict, ...] = ()
    changes: tuple[Change, ...] = ()

    def records(self, step: int) -> list[dict]:
        """settings.json's change list once the run resumed at ``step``."""
        return [*self.history, *(change.record(step) for change in self.changes)]


_FIXED_BECAUSE = ("such settings decide what the checkpoint holds (the network, the method's "
                  "state, the mixed_float16 loss scale, the weight average)")


def _fixed_field(path: str) -> bool:
    """Whether no change of the field at ``path`` can be resumed (module docstring)."""
    return path in S.FIXED_ON_RESUME or path.split(".")[0] in S.FIXED_SECTIONS_ON_RESUME


def _is_fixed(change: Change) -> bool:
    """Whether ``change`` alters what the checkpoint holds (module docstring)."""
    if change.path == "loop.precision":
        return "mixed_float16" in (change.old, change.new)
    if change.path == "optimizer.weight_average_decay":
        return (change.old is None) != (change.new is None)
    return _fixed_field(change.path)


def check_allowed_names(names: Iterable[str]) -> tuple[str, ...]:
    """``names`` as a tuple; ValueError listing the valid field names for an unknown one, and
    naming a field no resumption may change (``settings.FIXED_ON_RESUME``, ``model.*``)."""
    names = tuple(names)
    leaves = S.leaves()
    unknown = [name for name in names if name not in [leaf.path for leaf in leaves]]
    if unknown:
        by_flag = {flag: leaf.path for leaf in leaves for flag in leaf.flags}
        hints = "".join(f" (--{n} sets {by_flag[n]})" for n in unknown if n in by_flag)
        valid = [leaf.path for leaf in leaves if not _fixed_field(leaf.path)]
        raise ValueError(f"--allow_changes names unknown setting(s) {', '.join(unknown)}"
                         f"{hints}; valid names: {', '.join(valid)}")
    fixed = [name for name in names if _fixed_field(name)]
    if fixed:
        raise ValueError(f"--allow_changes names {', '.join(fixed)}, which a resumed run cannot "
                         f"change: {_FIXED_BECAUSE}. Train a new run in another --model_dir "
                         f"({_DOC})")
    return names


def _comparable(leaf: S.Leaf, value):
    """``value`` in its JSON form, a folder path made absolute."""
    if leaf.meta.get("path") and isinstance(value, str):
        value = os.path.abspath(value)
    return json.loads(json.dumps(value))


def _recorded(values: dict, leaf: S.Leaf, path: str):
    """The value settings.json ``values`` (at ``path``) record for ``leaf``, or
    NOT_RECORDED; ValueError naming the file when a section is not an object."""
    holder = values
    if leaf.section:
        holder = values.get(leaf.section, {})
        if not isinstance(holder, dict):
            raise ValueError(f"{path}: {leaf.section!r} must be an object of settings, got "
                             f"{holder!r}")
    return _comparable(leaf, holder[leaf.name]) if leaf.name in holder else NOT_RECORDED


def differences(values: dict, settings: S.TrainSettings, path: str,
                unknown: Iterable[str] = ()) -> list[Change]:
    """The fields whose value in ``settings`` differs from the recorded ``values`` (read from
    ``path``), in field order; the fields named in ``unknown`` are not compared."""
    unknown = set(unknown)
    out = []
    for leaf in S.leaves():
        if leaf.path in unknown:
            continue
        old, new = _recorded(values, leaf, path), _comparable(leaf, S.leaf_value(settings, leaf))
        if old != new:
            out.append(Change(leaf.path, old, new))
    return out


def _is_free(change: Change, values: dict, settings: S.TrainSettings) -> bool:
    """Whether ``change`` needs no permission (module docstring)."""
    if change.path in S.FREE_ON_RESUME:
        return True
    if change.path != S.ITERATIONS:
        return False
    try:
        recorded = S.OptimizerSettings(**values["optimizer"])
    except (KeyError, TypeError):
        return False
    return not (schedule_uses_iterations(recorded)
                or schedule_uses_iterations(settings.optimizer))


def _show(value) -> str:
    return value if value is NOT_RECORDED else repr(value)


def _describe(change: Change) -> str:
    """``name (--flag): old -> new``."""
    leaf = {leaf.path: leaf for leaf in S.leaves()}[change.path]
    flag = (", ".join(f"--{f}" for f in leaf.flags) if leaf.flags
            else f"--params_override={change.path}=...")
    return f"{change.path} ({flag}): {_show(change.old)} -> {_show(change.new)}"


def _check_same_training_frames(model_dir: str, values: dict, settings: S.TrainSettings) -> None:
    """SettingsChangedError when ``settings`` would hold out a validation split of the training
    frames and the recorded run (settings.json ``values``) did not, or the reverse: periodic
    evaluation on the validation split (``TrainSettings.holds_out_validation``) changes the
    frames a run trains on, which no resume may do."""
    loop = values.get("loop") or {}
    recorded = bool(loop.get("eval_every")) and loop.get("best_split") == S.VALIDATION
    if recorded == settings.holds_out_validation:
        return
    if recorded:
        how = ("trained without its validation split, which periodic evaluation on it holds "
               "out: resume it with its --eval_every and --best_split=validation")
    else:
        how = ("trained on every labelled training frame, and periodic evaluation on a "
               "validation split (--eval_every with --best_split=validation) would hold some "
               "of them out: resume it without --eval_every, or with --best_split=test")
    raise SettingsChangedError(f"{model_dir!r} holds a run that {how}, or train a new run in "
                               f"another --model_dir ({_DOC})")


def check_resume(model_dir: str, settings: S.TrainSettings, allow_changes: Iterable[str] = (),
                 unknown: Iterable[str] = ()) -> Resume:
    """Whether resolved ``settings`` may train in ``model_dir`` (module docstring); reads
    only, writes nothing.

    Args:
      model_dir: the run directory; without a checkpoint it holds no run to resume.
      settings: the resolved settings of this call.
      allow_changes: dotted field names that may differ from the record, each of which must.
      unknown: dotted field names whose value is not known yet (the train command's fields
        filled in after loading the data); not compared.
    Returns:
      the :class:`Resume` whose ``records(step)`` is settings.json's next change list.
    Raises:
      ValueError: an unknown name in ``allow_changes``; ``allow_changes`` without a run to
        resume; an unreadable settings.json. SettingsChangedError (a ValueError): a
        difference not allowed (all listed); an allowed name that does not differ.
    """
    allowed, unknown = check_allowed_names(allow_changes), tuple(unknown)
    checkpoint = tf.train.latest_checkpoint(model_dir) if os.path.isdir(model_dir) else None
    if checkpoint is None:
        if allowed:
            raise ValueError(f"--allow_changes={','.join(allowed)}, but {model_dir!r} holds no "
                             "checkpoint, so no run to resume: leave --allow_changes out")
        return Resume()
    path = os.path.join(model_dir, SETTINGS_FILE)
    values, history = read_settings(model_dir)
    _check_same_training_frames(model_dir, values, settings)
    changes = differences(values, settings, path, unknown)
    refused = [c for c in changes if _is_fixed(c)
               or (c.path not in allowed and not _is_free(c, values, settings))]
    if refused:
        fixed = [c.path for c in refused if _is_fixed(c)]
        names = ",".join(c.path for c in refused if not _is_fixed(c))
        can_allow = (f"to change {'them' if not fixed else names} from that checkpoint on, add "
                     f"--allow_changes={names}; " if names else "")
        cannot = (f"{', '.join(fixed)} cannot change in a resumed run, as "
                  f"{_FIXED_BECAUSE}; " if fixed else "")
        raise SettingsChangedError(
            f"{model_dir!r} holds a run (latest checkpoint {os.path.basename(checkpoint)}) "
            f"whose {SETTINGS_FILE} records other settings: "
            f"{'; '.join(_describe(c) for c in refused)}. To resume it, give the recorded "
            f"values (or leave those flags out); {can_allow}{cannot}or train a new run in "
            f"another --model_dir ({_DOC})")
    changed = {c.path for c in changes}
    unchanged = [name for name in allowed if name not in changed and name not in unknown]
    if unchanged:
        raise SettingsChangedError(
            f"--allow_changes names {', '.join(unchanged)}, which the run in {model_dir!r} "
            f"already has ({path}): name only the settings that change, so that the record of "
            "changes stays true")
    return Resume(checkpoint, tuple(history), tuple(changes))
