"""The held-out validation split: its frames, their absence from every training stream, and
the periodic evaluation that runs on them."""
import dataclasses
import json
import shutil

import cv2
import numpy as np
import pytest

from ssl_pose import config
from ssl_pose.data import layout, pipeline, sources
from ssl_pose.data.augment import policies
from ssl_pose.data.augment.policies import RANDOM_SWAP, Policy
from ssl_pose.data.records import FrameRecord, split_validation, validation_size
from ssl_pose.model import build_dau_net
from ssl_pose.training import model_config
from ssl_pose.training import settings as S
from ssl_pose.training.data import training_dataset_fn
from ssl_pose.training.periodic_evaluation import PeriodicEvaluation

SPEC = config.ENDOVIS_SPEC
SIZE = (32, 40)
FRACTION = 0.4
# The marked stand-in below: training sequence -> frames labelled (all but the last one).
LABELLED = {1: (1, 2, 3, 4, 5), 2: (1, 2, 3, 4), 3: (1, 2, 3, 4), 4: (1, 2, 3, 4)}
# ceil(0.4 * 5) = 2 and ceil(0.4 * 4) = 2: the first two labelled frames of each sequence.
VALIDATION_KEYS = {f"train{s}/{k:06d}" for s in LABELLED for k in (1, 2)}
TRAINING_KEYS = {f"train{s}/{k:06d}" for s, frames in LABELLED.items() for k in frames[2:]}
UNLABELLED_KEYS = {"train1/000006", "train2/000005", "train3/000005", "train4/000005"}


@pytest.fixture(scope="module")
def marked_root(smoke_endovis_root, tmp_path_factory):
    """A copy of the smoke stand-in whose training frames are all labelled except the last of
    each sequence (each entry gets the annotations of the sequence's first labelled entry), and
    whose expected validation frames (VALIDATION_KEYS) are painted white, so that any part of
    them in a training image shows as a white column."""
    root = str(tmp_path_factory.mktemp("marked") / "endovis")
    shutil.copytree(smoke_endovis_root, root)
    labels = layout.endovis_labels_dir(root)
    for s, frames in LABELLED.items():
        path = layout.endovis_label_file(labels, "train", s)
        with open(path) as f:
            entries = json.load(f)
        annotations = next(e["annotations"] for e in entries if e["annotations"])
        for k, entry in enumerate(entries, start=1):
            entry["annotations"] = annotations if k in frames else []
        with open(path, "w") as f:
            json.dump(entries, f)
        for k in (1, 2):
            frame = layout.endovis_frame_path(root, "train", s, k)
            cv2.imwrite(frame, np.full_like(cv2.imread(frame), 255))
    return root


def marked_source(root, fraction):
    source = sources.resolve_source("endovis", data_root=root)
    return dataclasses.replace(source, validation_fraction=fraction)


def tiny_settings(method="supervised", augment="none", **loop):
    return S.resolve(S.TrainSettings(
        method=method, model=S.ModelSettings(base_features=4, depth=2),
        data=S.DataSettings(input_size=SIZE, augment=augment, label_noise=0.0,
                            validation_fraction=FRACTION),
        loop=S.LoopSettings(batch_size=5, **loop)))


@pytest.fixture(scope="module")
def reference_images(marked_root):
    """key -> input-size image of every training frame of the marked stand-in."""
    records, _ = sources.load_split(sources.resolve_source("endovis", data_root=marked_root),
                                    "train")
    table = pipeline.make_frame_table(records, SPEC, SIZE, scan=True)
    ds = pipeline.build_eval_dataset(SPEC, table, SIZE, batch_size=8, with_targets=False)
    out = {}
    for batch in ds:
        for i, image in zip(batch["index"].numpy(), batch["image"].numpy()):
            out[table.records[i].key] = image
    return out


def frame_keys(images, reference):
    """The reference key of each streamed image (exactly equal pixels)."""
    keys = []
    for image in images:
        match = [k for k, ref in reference.items() if np.array_equal(ref, image)]
        assert len(match) == 1 or all(k in VALIDATION_KEYS for k in match), match
        keys.append(match[0] if match else None)
    return keys


def white_columns(images):
    """Number of images with a column that is white (1.0) from top to bottom."""
    return int(sum(np.any(np.all(img >= 1.0, axis=(0, 2))) for img in images))


def test_split_is_the_first_ceil_fraction_labelled_frames_of_each_sequence(marked_root):
    source = marked_source(marked_root, FRACTION)
    validation, _ = sources.load_split(source, "validation")
    training, _ = sources.load_split(source, "train")
    assert {r.key for r in validation} == VALIDATION_KEYS
    assert {r.key for r in training if r.labelled} == TRAINING_KEYS
    assert {r.key for r in training if not r.labelled} == UNLABELLED_KEYS
    again, _ = sources.load_split(source, "validation")
    assert [r.key for r in again] == [r.key for r in validation]
    test, _ = sources.load_split(source, "test")
    full_test, _ = sources.load_split(sources.resolve_source("endovis", data_root=marked_root),
                                      "test")
    assert [r.key for r in test] == [r.key for r in full_test]  # the test split is untouched


def test_validation_size_rounds_up_and_ignores_float_noise():
    assert [validation_size(n, 0.1) for n in (210, 240, 252, 238)] == [21, 24, 26, 24]
    assert validation_size(10, 0.7) == 7  # 0.7 * 10 is 7.000000000000001 in floats
    assert validation_size(1, 0.1) == 1 and validation_size(0, 0.1) == 0


@pytest.mark.parametrize("fraction", [0.0, -0.1, 1.0, 1.5])
def test_bad_fraction_is_one_clear_error(fraction):
    record = FrameRecord("endovis", "train", 1, 1, "x.png", np.zeros((1, 5, 2), np.float32),
                         ("tool1",), True)
    expected = rf"validation_fraction must be in \(0, 1\).*got {fraction}"
    with pytest.raises(ValueError, match=expected):
        split_validation([record, record], fraction)
    with pytest.raises(ValueError, match=expected):
        S.resolve(S.TrainSettings(data=S.DataSettings(validation_fraction=fraction)))


def test_a_split_leaving_no_labelled_training_frame_is_refused():
    records = [FrameRecord("endovis", "train", s, 1, f"{s}.png", np.zeros((1, 5, 2), np.float32),
                           ("tool1",), True) for s in (1, 2)]
    with pytest.raises(ValueError, match="holds out all 2 labelled frames.*none is left"):
        split_validation(records, 0.1)


def test_validation_split_needs_a_fraction(marked_root):
    source = sources.resolve_source("endovis", data_root=marked_root)
    with pytest.raises(ValueError, match="holds out no validation split"):
        sources.load_split(source, "validation")


def test_labelled_stream_yields_every_training_frame_and_no_validation_frame(
        marked_root, reference_images):
    settings = tiny_settings()
    dataset_fn, info = training_dataset_fn(settings, marked_source(marked_root, FRACTION))
    assert info["labelled"] == len(TRAINING_KEYS) == 9
    images = [img for b in dataset_fn(0).take(4) for img in b["image"].numpy()]  # 20 >= 9
    assert set(frame_keys(images, reference_images)) == TRAINING_KEYS


def test_a_run_that_holds_out_validation_leaves_it_out_of_any_source(marked_root):
    """The settings decide: a source that names no fraction still loses the validation frames
    when the run selects on the validation split."""
    settings = tiny_settings(eval_every=1, best_metric="map_mse", best_mode="min")
    plain = sources.resolve_source("endovis", data_root=marked_root)
    assert training_dataset_fn(settings, plain)[1]["labelled"] == len(TRAINING_KEYS)
    assert training_dataset_fn(tiny_settings(), plain)[1]["labelled"] == (
        len(TRAINING_KEYS) + len(VALIDATION_KEYS))


def test_mixed_stream_keeps_the_unlabelled_frames(marked_root, reference_images):
    settings = tiny_settings("mean_teacher")
    dataset_fn, info = training_dataset_fn(settings, marked_source(marked_root, FRACTION))
    assert info["others"] == "4 unlabelled"
    batches = [b["image"].numpy() for b in dataset_fn(0).take(8)]  # 4 + 1 per batch
    labelled = frame_keys([img for b in batches for img in b[:4]], reference_images)
    unlabelled = frame_keys([b[4] for b in batches], reference_images)
    assert set(labelled) == TRAINING_KEYS and set(unlabelled) == UNLABELLED_KEYS


@pytest.mark.slow
def test_random_swap_partners_are_never_validation_frames(marked_root, monkeypatch):
    """Every sample random-swapped: no image holds a white (validation) column, while the same
    stream without the hold-out does (so the check can see a validation partner)."""
    swap_every_sample = Policy("swap_every_sample", ((RANDOM_SWAP,),))
    # Settings name their policy (settings.json records the name): register this one.
    monkeypatch.setitem(policies.POLICIES, swap_every_sample.name, swap_every_sample)
    settings = tiny_settings(augment=swap_every_sample.name)
    held_out = training_dataset_fn(settings, marked_source(marked_root, FRACTION))[0]
    images = [img for b in held_out(0).take(12) for img in b["image"].numpy()]
    assert white_columns(images) == 0
    everything = training_dataset_fn(
        settings, sources.resolve_source("endovis", data_root=marked_root))[0]
    assert white_columns([img for b in everything(0).take(12) for img in b["image"].numpy()]) > 0


def test_periodic_evaluation_runs_on_the_validation_frames(marked_root):
    settings = tiny_settings(eval_every=1, best_metric="map_mse", best_mode="min")
    assert settings.holds_out_validation
    evaluation = PeriodicEvaluation(settings, marked_source(marked_root, FRACTION), batch_size=3)
    assert {r.key for r in evaluation.records} == VALIDATION_KEYS
    assert "seen/f1" in evaluation.metric_names and "unseen/f1" not in evaluation.metric_names
    metrics = evaluation(build_dau_net(**model_config(settings)), 1)
    assert np.isfinite(metrics["map_mse"]) and set(metrics) == set(evaluation.metric_names)


def test_test_split_selection_holds_nothing_out(marked_root):
    settings = tiny_settings(eval_every=1, best_split="test")
    assert not settings.holds_out_validation
    assert not tiny_settings().holds_out_validation  # no periodic evaluation: no hold-out
    evaluation = PeriodicEvaluation(settings, sources.resolve_source("endovis",
                                                                     data_root=marked_root),
                                    batch_size=4)
    test, _ = sources.load_split(sources.resolve_source("endovis", data_root=marked_root), "test")
    assert [r.key for r in evaluation.records] == [r.key for r in test if r.labelled]
    assert "unseen/f1" in evaluation.metric_names


def test_real_endovis_split_sizes_follow_table1(endovis_labels_dir):
    source = dataclasses.replace(sources.resolve_source("endovis", labels_dir=endovis_labels_dir),
                                 validation_fraction=0.1)
    validation, _ = sources.load_split(source, "validation")
    training, _ = sources.load_split(source, "train")
    per_sequence = {s: [r for r in validation if r.sequence == s] for s in (1, 2, 3, 4)}
    # Table 1: 210 / 240 / 252 / 238 labelled; ceil(0.1 * n)
    assert {s: len(v) for s, v in per_sequence.items()} == {1: 21, 2: 24, 3: 26, 4: 24}
    # train1 is labelled every 5th frame from frame 60
    assert [r.frame_index for r in per_sequence[1]] == list(range(60, 161, 5))
    for s, held in per_sequence.items():
        kept = [r.frame_index for r in training if r.labelled and r.sequence == s]
        assert max(r.frame_index for r in held) < min(kept)  # one block at the start
    assert sum(r.labelled for r in training) == 940 - 95
    assert sum(not r.labelled for r in training) == 4479 - 940  # unlabelled frames all kept
    assert not {r.key for r in validation} & {r.key for r in training}


def test_rmit_smoke_split_holds_the_first_labelled_frame_of_each_sequence(smoke_rmit_root):
    plain = sources.resolve_source("rmit", data_root=smoke_rmit_root)
    everything = [r for r in sources.load_split(plain, "train")[0] if r.labelled]
    source = dataclasses.replace(plain, validation_fraction=0.1)
    validation, _ = sources.load_split(source, "validation")
    training, _ = sources.load_split(source, "train")
    # ceil(0.1 * n) = 1 frame of each sequence, its first labelled one
    first = {s: min(r.frame_index for r in everything if r.sequence == s) for s in (1, 2, 3)}
    assert [(r.sequence, r.frame_index) for r in validation] == sorted(first.items())
    assert sum(r.labelled for r in training) == len(everything) - 3


@pytest.mark.slow
def test_evaluate_command_reads_the_validation_split(marked_root, tmp_path, run_in_process):
    def evaluate(*args, expect_ok=True):
        return run_in_process("evaluate", *args, expect_ok=expect_ok)

    labels = f"--endovis_labels={layout.endovis_labels_dir(marked_root)}"
    proc = evaluate("--oracle", labels, "--split=validation", "--validation_fraction=0.4",
                    "--input_height=32", "--input_width=40", f"--output_dir={tmp_path}")
    assert "endovis validation: 8 labelled frames" in proc.stdout
    bad = evaluate("--oracle", labels, "--split=validation", "--validation_fraction=1",
                   expect_ok=False)
    assert bad.returncode != 0
    assert "validation_fraction must be in (0, 1)" in bad.stderr
