"""Runs of the paper tables: a declarative spec, and a runner with a settings-hash cache.

A :class:`RunSpec` says what one trained model of a table is, by what differs from the paper's
defaults (dataset, method, paper model name, a few training settings as typed ``(settings path,
value)`` overrides, checked against the TrainSettings fields when the run is defined and turned
into train flags by ``ssl_pose.training.settings_flags``). The :class:`Runner` turns it
into exactly the commands a user would type, runs them as subprocesses with their output
streamed through (or, asked to, in this interpreter: ``in_process``), and caches the result::

    python -m experiments.pseudo_label --checkpoint=<teacher dir> --output=<dir>/pseudo_labels ...
    python -m experiments.train --dataset=... --method=... --model_dir=<dir> ...
    python -m experiments.evaluate --dataset=... --checkpoint=<dir> --output_dir=<dir>/eval-<rule>

(the first only for pseudo-labelling, whose teacher is another run, trained first).

Cache: a run lives in ``<results_dir>/runs/<key>/`` with ``key = <dataset>-<method>-<name>-
<hash>`` (``<name>`` prefixed with "sweep-" for a sweep-scale run whose sizes differ from the
main run's); the hash (12 hex digits of SHA-256) covers the run's resolved settings: every flag
passed to the train command except its output folders, the profile, the data source (the
synthetic stand-in's profile and generator version, or the real data folders), the package
version, and, for pseudo-labelling, the teacher's hash and the pseudo-label flags. Source code
is not hashed: after changing training code, pass ``--force``. Each step writes a marker
(``train_done.json``, ``pseudo_labels_done.json``, ``eval-*/eval_done.json``) holding the
settings it ran with, the git commit of the code that ran it and when it finished, last; a
step whose marker holds the same settings (compared as the JSON they are stored as) is reused
by every table (the supervised EndoVis model serves Tables 5, 6, 9 and the pseudo labels), and
a step without one is run again (training resumes from the folder's latest checkpoint).
Changed settings give another hash and so another folder: a model is never reused after its
settings change. A step's settings include when its input was made: an evaluation is redone
when its model was trained again, and a pseudo-labelling run whose teacher was trained again
after its pseudo labels were made is removed and made again (pseudo labels, then the student
from scratch). ``--force`` and that removal refuse a run folder that a live training holds
(``ssl_pose.run_lock``).
"""
from __future__ import annotations

import dataclasses
import datetime
import glob
import hashlib
import json
import os
import re
import shlex
import shutil
import subprocess
import sys
import time
from typing import Any

import ssl_pose
from ssl_pose import config, hardware, run_lock
from ssl_pose.jsonfile import read_json, write_json
from ssl_pose.postprocess.settings import PostprocessSettings
from ssl_pose.reproduction.profiles import MAIN, SCALES, Profile
from ssl_pose.training import settings_flags

TRAIN_MODULE = "experiments.train"
EVALUATE_MODULE = "experiments.evaluate"
PSEUDO_LABEL_MODULE = "experiments.pseudo_label"
TRAIN_MARKER = "train_done.json"
PSEUDO_LABEL_MARKER = "pseudo_labels_done.json"
EVAL_MARKER = "eval_done.json"
METRICS_FILE = "metrics.json"
PSEUDO_LABEL_DIR = "pseudo_labels"
PSEUDO_LABEL_DIR_FLAG = settings_flags.flag_of("pseudo_label.folder")
CROPS_FLAG = "rmit_crops"  # evaluate flag selecting Table 2's bounding-box crops
# Settings a RunSpec gives through its own attributes or the runner through the data source.
RUNNER_SETTINGS = ("dataset", "method", "data.data_root", "data.rmit_crops",
                   "pseudo_label.folder")
PARSE_FLAG = "parse"  # evaluate / pseudo-label flag: PostprocessSettings.parse
HASH_LENGTH = 12
REPO_ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


class CommandError(RuntimeError):
    """A child command failed; the message names the command and its exit code."""


@dataclasses.dataclass(frozen=True)
class RunSpec:
    """One trained model of a paper table.

    Attributes:
      name: readable variant name, part of the cache key (e.g. "baseline", "vat-eps0.1").
      dataset: "endovis" or "rmit".
      method: "supervised", "mean_teacher", "vat" or "pseudo_label".
      model: the paper's model name ("DAU-Net-64-3", "DAU-Net-32-3"); the profile maps it to
        the width trained.
      settings: training settings that differ from the defaults, ``(settings path, value)``
        pairs (``settings_flags``) sorted by their train flag's name; checked here.
      crops: train and evaluate on RMIT bounding-box crops (Table 2).
      teacher: pseudo-labelling only: the supervised run whose predictions become the labels.
      pseudo_label_flags: extra flags of the pseudo-label command, ``(name, value)`` pairs.
      scale: the profile's "main" or "sweep" run sizes (``profiles``: the quick profile trains
        the many models of the sweep tables smaller).
    """

    name: str
    dataset: str
    method: str = "supervised"
    model: str = "DAU-Net-64-3"
    settings: tuple[tuple[str, Any], ...] = ()
    crops: bool = False
    teacher: "RunSpec | None" = None
    pseudo_label_flags: tuple[tuple[str, Any], ...] = ()
    scale: str = MAIN

    def __post_init__(self):
        config.get_spec(self.dataset)
        if self.scale not in SCALES:
            raise ValueError(f"run {self.name!r}: unknown scale {self.scale!r}; expected one "
                             f"of {SCALES}")
        if (self.method == "pseudo_label") != (self.teacher is not None):
            raise ValueError(f"run {self.name!r}: a teacher run is given exactly when the method "
                             f"is pseudo_label (method {self.method!r})")
        if self.crops and self.dataset != config.RMIT:
            raise ValueError(f"run {self.name!r}: bounding-box crops exist for RMIT only")
        owned = sorted({path for path, _ in self.settings} & set(RUNNER_SETTINGS))
        if owned:
            raise ValueError(f"run {self.name!r}: {owned} are set by the RunSpec's own "
                             "attributes or the data source, not its settings")
        try:
            settings_flags.to_flags(self.settings)
        except ValueError as e:
            raise ValueError(f"run {self.name!r}: {e}") from None

    @property
    def train_flags(self) -> dict[str, Any]:
        """The train flags of ``settings``."""
        return settings_flags.to_flags(self.settings)


def run(name: str, dataset: str, method: str = "supervised", model: str = "DAU-Net-64-3", *,
        settings: dict[str, Any] | None = None, crops: bool = False,
        teacher: RunSpec | None = None, pseudo_label_flags=None, scale: str = MAIN) -> RunSpec:
    """A RunSpec in one line:
    ``run("dropout", "rmit", model="DAU-Net-32-3", settings={"model.dropout": 0.3})``."""
    pairs = settings_flags.check_overrides((settings or {}).items())
    ordered = tuple(sorted(pairs, key=lambda pair: settings_flags.flags_of(pair[0])))
    return RunSpec(name, dataset, method, model, ordered, crops, teacher,
                   tuple(sorted((pseudo_label_flags or {}).items())), scale)


@dataclasses.dataclass(frozen=True)
class EvalSpec:
    """How a run is evaluated: the metric rule, the instrument parse (``PostprocessSettings.
    parse``; always passed to the evaluate command, so the cache follows it) and any extra
    evaluate flags."""

    rule: str = "paper"
    flags: tuple[tuple[str, Any], ...] = ()
    parse: str = PostprocessSettings.parse

    @property
    def folder(self) -> str:
        """Name of the run's sub-folder holding this evaluation, e.g. "eval-paper" (the
        default parse) or "eval-paper-parse=extended"."""
        parse = () if self.parse == PostprocessSettings.parse else ((PARSE_FLAG, self.parse),)
        extra = "".join(f"-{_slug(k)}={_slug(_flag_value(v))}" for k, v in parse + self.flags)
        return f"eval-{self.rule}{extra}"


@dataclasses.dataclass(frozen=True)
class DataConfig:
    """Where the runs' data come from: the real folders, or the synthetic stand-in.

    ``profile.real_data`` requires ``endovis_root`` / ``rmit_root`` for the datasets used
    (checked by :meth:`check`); otherwise the stand-in of ``profile.synthetic_profile`` is used
    and the folders must be None.
    """

    profile: Profile
    endovis_root: str | None = None
    endovis_labels: str | None = None
    rmit_root: str | None = None

    def root(self, dataset: str) -> str | None:
        return self.endovis_root if dataset == config.ENDOVIS else self.rmit_root

    @property
    def synthetic(self) -> bool:
        return not self.profile.real_data

    def check(self, datasets) -> None:
        """ValueError naming the missing flag when a real-data profile lacks a dataset's root."""
        if self.synthetic:
            return
        for dataset in datasets:
            if self.root(dataset) is None:
                raise ValueError(
                    f"profile {self.profile.name!r} runs on the real data, but no {dataset} "
                    f"folder was given: pass --data_root (holding {dataset}/) or "
                    f"--{dataset}_root (layouts: data/README.md)")

    def flags(self, dataset: str) -> dict[str, Any]:
        """Data flags of the train / evaluate / pseudo-label commands for ``dataset``."""
        if self.synthetic:
            return {"profile": self.profile.synthetic_profile}
        flags = {"data_root": os.path.abspath(self.root(dataset))}
        if dataset == config.ENDOVIS and self.endovis_labels:
            flags["endovis_labels"] = os.path.abspath(self.endovis_labels)
        return flags

    def identity(self, dataset: str) -> dict[str, Any]:
        """What of the data source enters the cache key."""
        if self.synthetic:
            from ssl_pose.data.synthetic import GENERATOR_VERSION

            return {"synthetic_profile": self.profile.synthetic_profile,
                    "generator_version": GENERATOR_VERSION}
        return {"real": self.flags(dataset)}

    def description(self, dataset: str) -> str:
        """One line for table headers: says SYNTHETIC for the stand-in, the profile's or a
        folder given as real data that holds its marker (``sources.describe_data``)."""
        if self.synthetic:
            return (f"SYNTHETIC stand-in (profile {self.profile.synthetic_profile}), "
                    "not the real data")
        return self._described(dataset)[1]

    def is_synthetic(self, dataset: str) -> bool:
        """Whether the data of ``dataset`` are the synthetic stand-in: the profile's, or a
        folder given as real data that holds its marker (``sources.describe_data``)."""
        return self.synthetic or self._described(dataset)[0]

    def _described(self, dataset: str) -> tuple[bool, str]:
        from ssl_pose.data import sources

        labels = self.endovis_labels if dataset == config.ENDOVIS else None
        return sources.describe_data(dataset, self.root(dataset), labels)


@dataclasses.dataclass(frozen=True)
class ResolvedRun:
    """A RunSpec made concrete for one profile and data source.

    Attributes:
      spec: the RunSpec.
      key: cache key, also the folder name under ``<results_dir>/runs``.
      digest: the settings hash ending the key.
      directory: the run folder (the train command's --model_dir).
      settings: what the key hashes (JSON-serialisable).
      train_flags: every train flag, in order (model_dir and pseudo_label_dir included).
      teacher: the resolved teacher run (pseudo-labelling), else None.
      pseudo_label_flags: every flag of the pseudo-label command (pseudo-labelling), else None.
      model_name: what the paper model becomes at this profile (e.g. "DAU-Net-16-4").
      input_size: network input (height, width) of the run.
    """

    spec: RunSpec
    key: str
    digest: str
    directory: str
    settings: dict
    train_flags: dict
    teacher: "ResolvedRun | None"
    pseudo_label_flags: dict | None
    model_name: str
    input_size: tuple[int, int]


def _flag_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (tuple, list)):
        return ",".join(_flag_value(v) for v in value)
    return str(value)


def command_argv(module: str, flags: dict[str, Any], python: str = sys.executable) -> list[str]:
    """``[python, -m, module, --name=value, ...]`` (booleans as true / false)."""
    return [python, "-m", module] + [f"--{k}={_flag_value(v)}" for k, v in flags.items()]


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9.=_-]+", "_", str(text)).strip("_")


def settings_hash(settings: dict) -> str:
    """12 hex digits of the SHA-256 of ``settings`` as canonical JSON (sorted keys)."""
    text = json.dumps(settings, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()[:HASH_LENGTH]


def resolve(spec: RunSpec, data: DataConfig, results_dir: str) -> ResolvedRun:
    """The concrete run of ``spec``: flags, settings, key and folder (nothing is run)."""
    dataset_profile = data.profile.dataset(spec.dataset, spec.scale)
    teacher = resolve(spec.teacher, data, results_dir) if spec.teacher is not None else None
    flags = settings_flags.to_flags((("dataset", spec.dataset), ("method", spec.method)))
    flags.update(data.flags(spec.dataset))
    flags.update(dataset_profile.train_flags(spec.model, crops=spec.crops))
    if spec.crops:
        flags.update(settings_flags.to_flags((("data.rmit_crops", True),)))
    flags.update(spec.train_flags)
    pl_flags = None
    settings = {
        "train_flags": {k: v for k, v in flags.items() if k not in ("data_root", "endovis_labels")},
        "profile": data.profile.name,
        "data": data.identity(spec.dataset),
        "package_version": ssl_pose.__version__,
    }
    if teacher is not None:
        pl_flags = {"dataset": spec.dataset, "checkpoint": teacher.directory,
                    "overwrite": True}  # a folder without its done-marker is incomplete
        pl_flags.update(data.flags(spec.dataset))
        pl_flags.update(input_height=teacher.input_size[0], input_width=teacher.input_size[1])
        # The parse counts the instruments of each prediction, so it enters the hash.
        own = {PARSE_FLAG: PostprocessSettings.parse, **dict(spec.pseudo_label_flags)}
        pl_flags.update(own)
        settings["teacher"] = teacher.digest
        settings["pseudo_label_flags"] = own
    digest = settings_hash(settings)
    runs_dir = os.path.join(os.path.abspath(results_dir), "runs")
    same = sorted(glob.glob(os.path.join(glob.escape(runs_dir), f"*-{digest}")))
    # A sweep run is named as such only where its sizes differ from the main run's.
    scaled = dataset_profile != data.profile.dataset(spec.dataset, MAIN)
    name = f"{spec.scale}-{spec.name}" if scaled else spec.name
    key = (os.path.basename(same[0]) if same
           else f"{_slug(f'{spec.dataset}-{spec.method}-{name}')}-{digest}")
    directory = os.path.join(runs_dir, key)
    if pl_flags is not None:
        pl_flags["output"] = os.path.join(directory, PSEUDO_LABEL_DIR)
        flags[PSEUDO_LABEL_DIR_FLAG] = pl_flags["output"]
    flags["model_dir"] = directory
    input_size = (int(flags["input_height"]), int(flags["input_width"]))
    return ResolvedRun(spec, key, digest, directory, settings, flags, teacher, pl_flags,
                       dataset_profile.model_name(spec.model), input_size)


def git_commit() -> str:
    """``git rev-parse HEAD`` of the repository (with "+dirty" for local changes), or
    "unknown" when git or the repository is unavailable."""
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO_ROOT, capture_output=True,
                              text=True, timeout=30)
        if head.returncode != 0:
            return "unknown"
        status = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"],
                                cwd=REPO_ROOT, capture_output=True, text=True, timeout=30)
        dirty = status.returncode == 0 and status.stdout.strip()
        return head.stdout.strip() + ("+dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


@dataclasses.dataclass
class StepRecord:
    """One step of a run as the table's JSON reports it: ``git_commit`` is the commit of the
    code that ran it (a reused step's, from its marker; "unknown" for a marker written before
    markers held it)."""

    step: str
    command: str
    reused: bool
    wall_time_s: float
    git_commit: str


def _as_stored(settings: dict) -> Any:
    """``settings`` as a marker's JSON gives them back (tuples become lists)."""
    return json.loads(json.dumps(settings))


class Runner:
    """Trains and evaluates RunSpecs through the commands, caching under ``results_dir``.

    Args:
      results_dir: the results folder; runs go to ``<results_dir>/runs/<key>/``.
      data: the DataConfig.
      force: train (and evaluate) every run again once in this Runner's life, even when a
        finished one with the same settings exists.
      python: interpreter of the child commands (default: this one).
      env: environment of the child commands (default: this process's).
      in_process: run each command's ``main`` in this interpreter (``in_process``) instead of
        a child process, sparing a TensorFlow import per step; ``python`` and ``env`` then do
        not apply (ValueError when given). The step markers and records are the same.
    Raises ValueError, before any command runs, when the commands' environment (``env``, or
    this process's) would have them train with frozen convolution weights
    (``hardware.check_weights_can_train``).
    """

    def __init__(self, results_dir: str, data: DataConfig, force: bool = False,
                 python: str = sys.executable, env: dict | None = None,
                 in_process: bool = False):
        if in_process and (python != sys.executable or env is not None):
            raise ValueError(f"Runner(in_process=True) runs the commands in this interpreter: "
                             f"python={python!r} and env={env!r} do not apply")
        hardware.check_weights_can_train(os.environ if env is None else env)
        self.results_dir = os.path.abspath(results_dir)
        self.data = data
        self.force = force
        self.python = python
        self.env = env
        self.in_process = in_process
        self._refreshed: set[str] = set()
        self.steps: dict[str, list[StepRecord]] = {}

    def resolve(self, spec: RunSpec) -> ResolvedRun:
        return resolve(spec, self.data, self.results_dir)

    def _step(self, run_key: str, name: str, marker: str, settings: dict, argv: list[str]) -> None:
        done = read_json(marker)
        command = shlex.join(argv)
        if done is not None and done.get("settings") == _as_stored(settings):
            self.steps.setdefault(run_key, []).append(
                StepRecord(name, done.get("command", command), True,
                           float(done.get("wall_time_s", 0.0)),
                           done.get("git_commit", "unknown")))
            print(f"[cache] {name} of {run_key}: reusing {os.path.dirname(marker)}", flush=True)
            return
        print(f"[run] {name} of {run_key}:\n  {command}", flush=True)
        commit = git_commit()
        start = time.monotonic()
        code = self._execute(argv)
        elapsed = time.monotonic() - start
        if code != 0:
            raise CommandError(f"{name} of run {run_key} failed with exit code {code} (its "
                               f"output is above): {command}")
        write_json(marker, {"settings": settings, "command": command, "wall_time_s": elapsed,
                            "git_commit": commit, "finished": _now()})
        self.steps.setdefault(run_key, []).append(
            StepRecord(name, command, False, elapsed, commit))

    def _execute(self, argv: list[str]) -> int:
        """Runs ``argv`` (``command_argv``'s ``[python, -m, module, flags...]``) in a child
        process, or in this one with ``in_process``; returns its exit status."""
        if not self.in_process:
            return subprocess.call(argv, env=self.env, cwd=REPO_ROOT)
        from ssl_pose.reproduction import in_process

        return in_process.run_command(argv[2], argv[3:])

    def _refresh(self, resolved: ResolvedRun) -> None:
        """With ``force``, delete the run folder the first time this Runner meets the run."""
        if self.force and resolved.key not in self._refreshed:
            self._refreshed.add(resolved.key)
            _remove_run(resolved.directory)

    def train(self, spec: RunSpec) -> ResolvedRun:
        """Make sure ``spec`` is trained (its teacher and pseudo labels first); returns it."""
        resolved = self.resolve(spec)
        self._refresh(resolved)
        if resolved.teacher is not None:
            self.train(spec.teacher)
        if resolved.pseudo_label_flags is not None:
            marker = os.path.join(resolved.directory, PSEUDO_LABEL_MARKER)
            teacher_marker = read_json(os.path.join(resolved.teacher.directory, TRAIN_MARKER))
            settings = {"run": resolved.settings, "teacher": resolved.teacher.digest,
                        "teacher_trained": (teacher_marker or {}).get("finished")}
            done = read_json(marker)
            if done is not None and done.get("settings") != _as_stored(settings):
                print(f"[stale] {resolved.key}: its pseudo labels are of another training of "
                      f"its teacher {resolved.teacher.key}; removing {resolved.directory} to "
                      "make them and the student again", flush=True)
                _remove_run(resolved.directory)
            os.makedirs(resolved.directory, exist_ok=True)
            self._step(resolved.key, "pseudo-labelling", marker, settings,
                       command_argv(PSEUDO_LABEL_MODULE, resolved.pseudo_label_flags,
                                    self.python))
        os.makedirs(resolved.directory, exist_ok=True)
        self._step(resolved.key, "training", os.path.join(resolved.directory, TRAIN_MARKER),
                   resolved.settings, command_argv(TRAIN_MODULE, resolved.train_flags,
                                                   self.python))
        return resolved

    def evaluate(self, spec: RunSpec, evaluation: EvalSpec = EvalSpec()) -> dict:
        """Train ``spec`` if needed, evaluate it (cached), and return its metrics.json."""
        resolved = self.train(spec)
        out = os.path.join(resolved.directory, evaluation.folder)
        flags = {"dataset": spec.dataset, "checkpoint": resolved.directory, "output_dir": out,
                 "metric_rule": evaluation.rule, PARSE_FLAG: evaluation.parse,
                 "input_height": resolved.input_size[0], "input_width": resolved.input_size[1]}
        flags.update(self.data.flags(spec.dataset))
        if spec.crops:
            flags[CROPS_FLAG] = True
        if "data.joints" in dict(spec.settings):  # trained on a joint subset: evaluated on it
            flags["joints"] = dict(spec.settings)["data.joints"]
        flags.update(dict(evaluation.flags))
        os.makedirs(out, exist_ok=True)
        trained = read_json(os.path.join(resolved.directory, TRAIN_MARKER)) or {}
        settings = {"run": resolved.settings, "trained": trained.get("finished"),
                    "eval_flags": {k: v for k, v in flags.items()
                                   if k not in ("checkpoint", "output_dir", "data_root",
                                                "endovis_labels")}}
        self._step(resolved.key, f"evaluation ({evaluation.folder})",
                   os.path.join(out, EVAL_MARKER), settings,
                   command_argv(EVALUATE_MODULE, flags, self.python))
        metrics = read_json(os.path.join(out, METRICS_FILE))
        if metrics is None:
            raise CommandError(f"the evaluate command finished but wrote no readable "
                               f"{os.path.join(out, METRICS_FILE)}")
        return metrics


def _now() -> str:
    """Local time, ISO 8601 to the microsecond: a step's "finished", which the steps that use
    its output compare (two trainings of one run within a second stay apart)."""
    return datetime.datetime.now().astimezone().isoformat(timespec="microseconds")


def _remove_run(directory: str) -> None:
    """Deletes the run folder ``directory`` (the runner's own output), unless a live training
    holds it: then ``run_lock.RunLockedError`` says which, and nothing is deleted."""
    if not os.path.isdir(directory):
        return
    with run_lock.RunLock(directory, command="experiments.tables (removing the run)") as lock:
        lock.acquire()
    shutil.rmtree(directory)
