import dataclasses
import os

import numpy as np
import pytest
import tensorflow as tf

from ssl_pose import config
from ssl_pose.data import augment, pipeline, pseudo_labels, sources, targets
from ssl_pose.data.records import select_joints

SPEC = config.ENDOVIS_SPEC
SIZE = (32, 40)


def _settings(**values) -> pipeline.PipelineSettings:
    """Pipeline settings at SIZE with the paper's batch (5 = 4 + 1) and label noise 0.01."""
    return pipeline.PipelineSettings(
        SIZE, **{"batch_size": 5, "label_noise": 0.01, "labelled_fraction": 0.8, **values})


@pytest.fixture(scope="module")
def train_records(smoke_endovis_root):
    source = sources.resolve_source("endovis", data_root=smoke_endovis_root)
    records, _ = sources.load_split(source, "train")
    return records


@pytest.fixture(scope="module")
def tables(train_records):
    labelled = pipeline.make_frame_table([r for r in train_records if r.labelled], SPEC, SIZE)
    unlabelled = pipeline.make_frame_table([r for r in train_records if not r.labelled], SPEC,
                                           SIZE)
    return labelled, unlabelled


def _take(ds, n):
    return [{k: v.numpy() for k, v in batch.items()} for batch in ds.take(n)]


@pytest.mark.slow
def test_resumed_stream_yields_the_same_batches_as_an_uninterrupted_one(tables):
    labelled, unlabelled = tables
    settings = _settings(augment_policy="endovis", seed=3)
    full = _take(pipeline.build_train_dataset("mixed", SPEC, labelled, settings,
                                              unlabelled=unlabelled), 4)
    resumed = _take(pipeline.build_train_dataset("mixed", SPEC, labelled, settings, start_step=2,
                                                 unlabelled=unlabelled), 2)
    for a, b in zip(full[2:], resumed):
        for key in a:
            np.testing.assert_array_equal(a[key], b[key])
    # Another seed gives other batches.
    other = _take(pipeline.build_train_dataset(
        "mixed", SPEC, labelled, dataclasses.replace(settings, seed=4), unlabelled=unlabelled), 1)
    assert not np.array_equal(other[0]["image"], full[0]["image"])


def test_the_random_swap_partner_is_another_row_drawn_uniformly():
    n, draws = 4, 4000
    for row in range(n):
        partners = [int(pipeline._partner_row(tf.constant(row, tf.int64), n,
                                              tf.constant([7, k], tf.int64)))
                    for k in range(0, draws, 8)]
        counts = np.bincount(partners, minlength=n)
        assert counts[row] == 0 and counts.sum() == draws // 8
        # 500 draws over the 3 other rows: each near 167 (binomial sd 10.5).
        assert all(120 < c < 215 for i, c in enumerate(counts) if i != row), counts
    assert int(pipeline._partner_row(tf.constant(0, tf.int64), 1, tf.constant([7, 0]))) == 0


def test_a_joint_subset_augments_every_sample_with_the_swap_ops(train_records):
    """On some EndoVis joints only, every labelled sample goes through the policy (swap sides
    and random swapping included) without error: the stream's error skipping would otherwise
    drop each sample that draws them."""
    spec = config.with_joints(SPEC, ["Head", "Shaft", "End"])
    records = select_joints([r for r in train_records if r.labelled], SPEC, spec)
    table = pipeline.make_frame_table(records, spec, SIZE)
    settings = _settings(augment_policy="endovis", seed=0)
    fn = pipeline._augmented(pipeline._Loader(table, spec, SIZE), len(table), settings,
                             pipeline._LABELLED)
    stage2 = augment.policy_stages("endovis")[1]
    drawn = set()
    for i in range(20):  # the draw of _augmented: the first of three seeds split off
        seed = pipeline._sample_seed(settings.seed, pipeline._LABELLED, i)
        aug_seed = tf.random.experimental.stateless_split(seed, 3)[0]
        drawn.add(stage2[int(augment.stage_choices("endovis", aug_seed)["stage2"])])
    assert {"swap_sides", "random_swap"} <= drawn
    samples = list(tf.data.Dataset.range(20).map(fn))  # raises on any sample's error
    assert len(samples) == 20 and samples[0]["targets"].shape == SIZE + (spec.num_maps,)


# zero_pseudo_targets is pseudo-labelling's: the mixed stream (mean teacher, VAT) ignores it.
@pytest.mark.parametrize("zero_pseudo_targets", [False, True])
def test_mixed_batch_is_four_labelled_then_one_unlabelled_with_zero_targets(
        tables, zero_pseudo_targets):
    labelled, unlabelled = tables
    settings = _settings(augment_policy="none", zero_pseudo_targets=zero_pseudo_targets)
    batch = _take(pipeline.build_train_dataset("mixed", SPEC, labelled, settings,
                                               unlabelled=unlabelled), 1)[0]
    assert batch["image"].shape == (5, 32, 40, 3)
    assert batch["targets"].shape == (5, 32, 40, 9)
    np.testing.assert_array_equal(batch["label_mask"], [1, 1, 1, 1, 0])
    assert not batch["targets"][4].any()
    assert batch["targets"][:4].max() > 0.5
    assert -1.0 <= batch["image"].min() and batch["image"].max() <= 1.0


def test_label_noise_is_one_uniform_value_per_sample(tables):
    labelled, _ = tables
    settings = _settings(augment_policy="none", label_noise=0.01)
    clean = dataclasses.replace(settings, label_noise=0.0)
    noisy = _take(pipeline.build_train_dataset("labelled", SPEC, labelled, settings), 1)[0]
    exact = _take(pipeline.build_train_dataset("labelled", SPEC, labelled, clean), 1)[0]
    diff = (noisy["targets"] - exact["targets"]).reshape(5, -1)
    np.testing.assert_allclose(diff, diff[:, :1] * np.ones_like(diff), atol=1e-6)
    assert np.all(np.abs(diff[:, 0]) <= 0.01) and len(np.unique(diff[:, 0].round(7))) == 5


def test_targets_follow_the_record_keypoints(tables):
    labelled, _ = tables
    settings = _settings(augment_policy="none", label_noise=0.0)
    ds = pipeline.build_eval_dataset(SPEC, labelled, SIZE, batch_size=len(labelled))
    batch = next(iter(ds))
    np.testing.assert_array_equal(batch["index"].numpy(), np.arange(len(labelled)))
    expected = targets.render_targets(tf.constant(labelled.keypoints), SPEC, SIZE).numpy()
    np.testing.assert_allclose(batch["targets"].numpy(), expected, atol=1e-6)
    assert settings.split_batch() == (4, 1)


def test_unreadable_frames_are_skipped_and_counted(train_records, tmp_path):
    records = [r for r in train_records if r.labelled][:3]
    broken = tmp_path / "broken.png"
    broken.write_bytes(open(records[1].image_path, "rb").read()[:100])
    records[1] = dataclasses.replace(records[1], image_path=str(broken))
    table = pipeline.make_frame_table(records, SPEC, SIZE)
    assert len(table) == 2
    assert [p.path for p in table.skipped] == [str(broken)]
    assert "truncated" in table.skipped[0].reason
    assert table.skipped_records == (records[1],)
    assert table.evaluated_records == [records[0], records[2], records[1]]


def test_a_training_sample_that_cannot_be_made_is_skipped_and_counted(train_records, tmp_path):
    """A cached frame damaged during a run: the stream drops its samples and the next element
    counts them (pipeline.SKIPPED_KEY), so the training loop can report them."""
    records = [r for r in train_records if r.labelled][:3]
    table = pipeline.make_frame_table(records, SPEC, SIZE, cache_dir=str(tmp_path / "cache"))
    with open(table.paths[1], "wb") as f:
        f.write(b"damaged")
    settings = _settings(augment_policy="none", batch_size=2)
    batches = _take(pipeline.build_train_dataset("labelled", SPEC, table, settings), 3)
    rows = [int(pipeline._record_index(tf.constant(i, tf.int64), 3, settings.seed,
                                       pipeline._LABELLED)) for i in range(12)]
    kept = [i for i, row in enumerate(rows) if row != 1][:6]
    expected = [i - previous - 1 for previous, i in zip([-1] + kept, kept)]
    assert [int(v) for b in batches for v in b[pipeline.SKIPPED_KEY]] == expected
    assert sum(expected) == rows[:kept[-1]].count(1) > 0


def test_an_evaluation_counts_a_skipped_frame_and_its_labels_as_misses(train_records, tmp_path):
    """Oracle maps of the readable frames: every label of theirs is found, every label of the
    unreadable one is a false negative."""
    from ssl_pose import evaluation

    records = [r for r in train_records if r.labelled and r.num_instruments][:3]
    broken = tmp_path / "broken.png"
    broken.write_bytes(b"not an image")
    records[1] = dataclasses.replace(records[1], image_path=str(broken))
    table = pipeline.make_frame_table(records, SPEC, SIZE)
    batches = [(b["index"].numpy(), b["targets"].numpy(), None)
               for b in pipeline.build_target_dataset(SPEC, table, SIZE, 8)]
    result = evaluation.evaluate(batches, table.evaluated_records, SPEC, SIZE)
    assert result.skipped == 1 and len(result.frames) == 2

    def labels(frames, j):
        return sum(int(np.isfinite(r.keypoints[:, j, 0]).sum()) for r in frames)

    summary = result.groups["all"]
    for j, name in enumerate(SPEC.joint_names):
        assert summary[name]["fn"] == labels([records[1]], j), name
        assert summary[name]["tp"] == labels([records[0], records[2]], j), name


def test_pseudo_stream_reads_the_soft_targets_of_a_pseudo_label_folder(tables, train_records,
                                                                        tmp_path):
    labelled, _ = tables
    frames = [r for r in train_records if not r.labelled][:2]
    entries = []
    for k, record in enumerate(frames):
        maps = np.full(SIZE + (9,), 0.25 * (k + 1), np.float32)
        name = pseudo_labels.map_file_name(record.split, record.sequence, record.frame_index)
        os.makedirs(tmp_path / os.path.dirname(name), exist_ok=True)
        (tmp_path / name).write_bytes(pseudo_labels.encode_maps(maps))
        entries.append(pseudo_labels.PseudoLabel("endovis", record.split, record.sequence,
                                                 record.frame_index, record.image_path,
                                                 2000.0, name))
    pseudo_labels.write_index(str(tmp_path), entries, SIZE + (9,), SIZE, {})
    settings = _settings(augment_policy="none", label_noise=0.0)
    batches = _take(pipeline.build_train_dataset("pseudo", SPEC, labelled, settings,
                                                 pseudo_folder=str(tmp_path)), 2)
    values = sorted(float(b["targets"][4].mean()) for b in batches)
    np.testing.assert_allclose(values, [0.25, 0.5])
    assert all(b["label_mask"].tolist() == [1, 1, 1, 1, 1] for b in batches)
    # With label noise, each pseudo target is its stored value (0.25 or 0.5 everywhere) plus
    # one offset in [-0.01, 0.01] on every pixel.
    noisy = _take(pipeline.build_train_dataset(
        "pseudo", SPEC, labelled, dataclasses.replace(settings, label_noise=0.01),
        pseudo_folder=str(tmp_path)), 2)
    for batch in noisy:
        target = batch["targets"][4]
        stored = 0.25 if abs(target.mean() - 0.25) < 0.02 else 0.5
        offset = target - stored
        np.testing.assert_allclose(offset, offset.flat[0], atol=1e-6)
        assert 0.0 < abs(offset.flat[0]) <= 0.01


def test_original_zero_targets_carry_the_per_sample_label_noise(tables):
    labelled, unlabelled = tables
    settings = _settings(augment_policy="none", label_noise=0.01, zero_pseudo_targets=True)
    batches = _take(pipeline.build_train_dataset("pseudo", SPEC, labelled, settings,
                                                 unlabelled=unlabelled), 4)
    offsets = []
    for batch in batches:
        assert batch["label_mask"].tolist() == [1, 1, 1, 1, 1]
        target = batch["targets"][4]
        np.testing.assert_array_equal(target, np.full(target.shape, target.flat[0]))
        offsets.append(float(target.flat[0]))
    assert all(0.0 < abs(u) <= 0.01 for u in offsets) and len(set(offsets)) == 4
    quiet = _take(pipeline.build_train_dataset(
        "pseudo", SPEC, labelled, dataclasses.replace(settings, label_noise=0.0),
        unlabelled=unlabelled), 2)
    assert all(not b["targets"][4].any() for b in quiet)


def test_bad_stream_settings_are_refused_before_work(tables):
    labelled, _ = tables
    with pytest.raises(ValueError, match="batch_size=1 .* 0 labelled \\+ 1 unlabelled"):
        _settings(batch_size=1).split_batch()
    with pytest.raises(ValueError, match="unknown stream 'both'"):
        pipeline.build_train_dataset("both", SPEC, labelled, _settings())
    with pytest.raises(ValueError, match="needs pseudo_folder"):
        pipeline.build_train_dataset("pseudo", SPEC, labelled, _settings())
    with pytest.raises(FileNotFoundError, match="not a pseudo-label folder"):
        pipeline.build_train_dataset("pseudo", SPEC, labelled, _settings(),
                                     pseudo_folder="/nonexistent/pseudo")


def test_frame_cache_gives_the_same_pixels_and_skips_undecodable_bodies(train_records, tmp_path):
    records = [r for r in train_records if r.labelled][:3]
    data = bytearray(open(records[2].image_path, "rb").read())
    data[60:4000] = bytes(len(data[60:4000]))  # header and IEND intact, body garbage
    corrupt = tmp_path / "corrupt.png"
    corrupt.write_bytes(bytes(data))
    records[2] = dataclasses.replace(records[2], image_path=str(corrupt))
    cached = pipeline.make_frame_table(records, SPEC, SIZE, cache_dir=str(tmp_path / "cache"))
    direct = pipeline.make_frame_table(records[:2], SPEC, SIZE, cache_dir=None)
    assert cached.cached and not direct.cached
    assert [p.path for p in cached.skipped] == [str(corrupt)]
    assert cached.skipped[0].reason == "image could not be decoded"
    for row in range(2):
        np.testing.assert_array_equal(cached.load_image(tf.constant(cached.paths[row])).numpy(),
                                      direct.load_image(tf.constant(direct.paths[row])).numpy())
    again = pipeline.make_frame_table(records[:2], SPEC, SIZE, cache_dir=str(tmp_path / "cache"))
    assert list(again.paths) == list(cached.paths)  # reused, not rebuilt


def test_rmit_crops_render_at_the_crop_scale_and_map_back_to_frame_pixels(smoke_rmit_root):
    from ssl_pose import evaluation

    full = config.RMIT_SPEC
    spec = config.with_joints(full, ["Tip1", "Tip2", "Shaft"])
    source = sources.resolve_source("rmit", data_root=smoke_rmit_root)
    records = select_joints([r for r in sources.load_split(source, "test")[0] if r.labelled],
                            full, spec)
    table = pipeline.make_frame_table(records, spec, (32, 32), crop=pipeline.CropSettings())
    x0, y0, x1, y1 = table.windows[0]
    # The window is the box of the three points widened by D on each side.
    kp = records[0].keypoints[0]
    d = max(np.ptp(kp[:, 0]), np.ptp(kp[:, 1]))
    assert x0 == max(0, np.floor(kp[:, 0].min() - d + 0.5))
    np.testing.assert_allclose(table.scales[0], [(x1 - x0) / 32, (y1 - y0) / 32], rtol=1e-6)
    batches = [(b["index"].numpy(), b["targets"].numpy(), None)
               for b in pipeline.build_target_dataset(spec, table, (32, 32), 8)]
    assert batches[0][1].shape[-1] == 3
    result = evaluation.evaluate(batches, list(table.records), spec, (32, 32),
                                 windows=table.windows)
    summary = result.groups["all"]
    # Oracle maps parsed at 32 x 32: every joint found, within about one crop pixel.
    for joint in spec.joint_names:
        assert summary[joint]["precision"] == 1.0
        assert summary[joint]["rmse"] < 1.0 * table.scales[:, 0].max()
