import json
import os

import numpy as np
import pytest
import tensorflow as tf

from ssl_pose import config
from ssl_pose.data import pseudo_labels


def test_maps_round_trip_through_tensorflow_ops(tmp_path):
    maps = np.linspace(-0.5, 1.5, 4 * 5 * 3, dtype=np.float32).reshape(4, 5, 3)
    path = tmp_path / "m.f16.zlib"
    path.write_bytes(pseudo_labels.encode_maps(maps))
    # The pipeline decodes with TF ops only; both decoders must agree with float16 rounding.
    raw = tf.io.decode_compressed(tf.io.read_file(str(path)), compression_type="ZLIB")
    tf_maps = tf.reshape(tf.io.decode_raw(raw, tf.float16), (4, 5, 3))
    expected = maps.astype(np.float16).astype(np.float32)
    np.testing.assert_array_equal(tf.cast(tf_maps, tf.float32).numpy(), expected)
    np.testing.assert_array_equal(pseudo_labels.decode_maps(path.read_bytes(), (4, 5, 3)), expected)


def test_index_round_trip_and_missing_folder_error(tmp_path):
    label = pseudo_labels.PseudoLabel("endovis", "train", 2, 17, "/x.png", 1234.5,
                                      pseudo_labels.map_file_name("train", 2, 17))
    pseudo_labels.write_index(str(tmp_path), [label], (8, 10, 9), (8, 10), {"rule": "paper"})
    labels, header = pseudo_labels.read_index(str(tmp_path))
    assert labels == [label]
    assert header["map_shape"] == [8, 10, 9]
    assert label.file == "maps/train2/000017.f16.zlib"
    with pytest.raises(FileNotFoundError, match="not a pseudo-label folder.*pseudo_labels.json"):
        pseudo_labels.read_index(str(tmp_path / "nowhere"))


# --- the pseudo_label command with a stand-in network whose outputs are known ---------------

SIZE = (64, 80)  # a quarter of EndoVis's 256 x 320 per side: TV thresholds scale by 1/4
class StandIn:
    """A network stand-in that returns the maps of frame ``i % len(maps)`` for the i-th frame
    it is given, whatever the image."""

    def __init__(self, maps):
        self.maps = maps
        self.output_shape = (None,) + maps.shape[1:]
        self.seen = 0

    def __call__(self, images, training=False):
        n = int(images.shape[0])
        out = self.maps[[(self.seen + i) % len(self.maps) for i in range(n)]]
        self.seen += n
        return tf.constant(out)


def _instrument_maps(instruments, weight=1.0):
    """(64, 80, 9) maps: exp(-d^2 / 4) at each joint and along each limb of the (5, 2) (x, y)
    map-pixel instruments (NaN: joint absent), times ``weight``."""
    rr, cc = np.mgrid[:SIZE[0], :SIZE[1]].astype(np.float64)
    maps = np.zeros(SIZE + (config.ENDOVIS_SPEC.num_maps,))
    for xy in instruments:
        for j, (x, y) in enumerate(xy):
            if np.isfinite(x):
                maps[..., j] += np.exp(-((cc - x) ** 2 + (rr - y) ** 2) / 4.0)
        for k, (a, b) in enumerate(config.ENDOVIS_SPEC.limbs):
            if np.isfinite(xy[[a, b]]).all():
                p, q = xy[a], xy[b]
                t = np.clip(((cc - p[0]) * (q[0] - p[0]) + (rr - p[1]) * (q[1] - p[1]))
                            / ((q - p) ** 2).sum(), 0, 1)
                d2 = (cc - p[0] - t * (q[0] - p[0])) ** 2 + (rr - p[1] - t * (q[1] - p[1])) ** 2
                maps[..., config.ENDOVIS_SPEC.num_joints + k] += np.exp(-d2 / 4.0)
    return (weight * maps).astype(np.float32)


LEFT = np.array([[25, 15], [25, 20], [20, 17], [12, 17], [4, 17]], float)
RIGHT = np.array([[55, 45], [55, 50], [60, 47], [67, 47], [75, 47]], float)
BLOB = np.full((5, 2), np.nan)
BLOB[4] = [70, 8]  # an End peak far from any instrument, joined by no limb


def _tv(maps):  # anisotropic total variation, computed here independently
    return float(np.abs(np.diff(maps, axis=0)).sum() + np.abs(np.diff(maps, axis=1)).sum())


@pytest.mark.slow
@pytest.mark.parametrize("parse", ["paper", "extended"])
def test_pseudo_label_command_counts_instruments_with_the_parse(parse, synthetic_data_dir,
                                                               smoke_endovis_root, tmp_path,
                                                               run_in_process, monkeypatch):
    from ssl_pose import run_dir
    from ssl_pose.data import sources

    two = _instrument_maps([LEFT, RIGHT])
    one_and_blob = _instrument_maps([LEFT]) + _instrument_maps([BLOB], 0.5)
    frames = np.stack([two, one_and_blob, np.zeros_like(two)])  # repeated over the frames
    tv_two, tv_one = _tv(two), _tv(one_and_blob)
    assert tv_one < tv_two
    # At 64 x 80 the thresholds are a quarter of those given (at 256 x 320). Two instruments
    # pass the multi threshold (between the two TVs); the one-instrument frame passes the
    # single threshold (half its TV) but not the multi one; the flat frame passes neither.
    multi, single = 4 * (tv_one + tv_two) / 2, 4 * tv_one / 2
    model_dir = tmp_path / "model"
    model_dir.mkdir()
    (model_dir / "model_config.json").write_text(json.dumps({"depth": 3}))
    monkeypatch.setattr(run_dir, "load_model", lambda path: (StandIn(frames), path))
    out = tmp_path / "pseudo"
    run_in_process("pseudo_label", f"--checkpoint={model_dir}", f"--output={out}",
                   "--profile=smoke", f"--input_height={SIZE[0]}", f"--input_width={SIZE[1]}",
                   f"--multi_threshold={multi}", f"--single_threshold={single}",
                   f"--parse={parse}", "--batch_size=4",
                   env={"SSL_POSE_DATA_DIR": synthetic_data_dir})
    source = sources.resolve_source("endovis", data_root=smoke_endovis_root)
    unlabelled = [r for r in sources.load_split(source, "train")[0] if not r.labelled]
    # The paper's parse sees one instrument beside the blob (kept at the single threshold);
    # the extended parse makes the blob a second instrument (judged by the multi threshold).
    kinds = (0, 1) if parse == "paper" else (0,)
    expected = {(r.sequence, r.frame_index) for i, r in enumerate(unlabelled) if i % 3 in kinds}
    labels, header = pseudo_labels.read_index(str(out))
    assert {(label.sequence, label.frame_index) for label in labels} == expected
    assert header["settings"]["instrument_count"] == f"post-processing parse '{parse}'"
    assert header["settings"]["scaled_thresholds"]["multi"] == pytest.approx(multi / 4)


@pytest.mark.slow
def test_no_confident_frame_fails_with_the_tv_and_thresholds_and_writes_nothing(
        synthetic_data_dir, tmp_path, run_in_process, monkeypatch):
    from ssl_pose import run_dir

    model_dir = tmp_path / "model"
    model_dir.mkdir()
    (model_dir / "model_config.json").write_text(json.dumps({"depth": 3}))
    frames = np.stack([_instrument_maps([LEFT, RIGHT])])
    monkeypatch.setattr(run_dir, "load_model", lambda path: (StandIn(frames), path))
    out = tmp_path / "pseudo"
    proc = run_in_process("pseudo_label", f"--checkpoint={model_dir}", f"--output={out}",
                          "--profile=smoke", f"--input_height={SIZE[0]}",
                          f"--input_width={SIZE[1]}", "--multi_threshold=1e9",
                          "--single_threshold=1e9", env={"SSL_POSE_DATA_DIR": synthetic_data_dir},
                          expect_ok=False)
    tv = _tv(frames[0])
    assert proc.returncode == 1
    assert "no frame passed the confidence rule 'paper' (kept 0 of 16)" in proc.stderr
    assert f"min {tv:.1f} / 25% {tv:.1f}" in proc.stderr  # every frame has this TV
    assert f"thresholds at {SIZE[0]}x{SIZE[1]}: multi {1e9 / 4:.1f}" in proc.stderr
    assert sorted(os.listdir(tmp_path)) == ["model"]  # no folder, no partial one


def test_an_interrupted_write_leaves_the_earlier_folder_and_no_partial_one(tmp_path,
                                                                           monkeypatch):
    from ssl_pose import pseudo_labelling
    from ssl_pose.pseudo_labelling import ConfidenceRule, write_pseudo_labels

    folder = tmp_path / "pseudo"
    folder.mkdir()
    earlier = pseudo_labels.PseudoLabel("endovis", "train", 1, 3, "/x.png", 900.0,
                                        pseudo_labels.map_file_name("train", 1, 3))
    pseudo_labels.write_index(str(folder), [earlier], (8, 10, 9), (8, 10), {"rule": "paper"})
    before = (folder / pseudo_labels.INDEX_NAME).read_bytes()

    def interrupted(predictor, table, rule, partial, source, on_batch):
        assert os.path.isdir(partial) and not os.listdir(partial)  # made empty for the writer
        with open(os.path.join(partial, "half-written"), "w") as f:
            f.write("x")
        raise KeyboardInterrupt

    monkeypatch.setattr(pseudo_labelling, "_write", interrupted)
    with pytest.raises(KeyboardInterrupt):
        write_pseudo_labels(None, None, ConfidenceRule(), str(folder), None)
    assert (folder / pseudo_labels.INDEX_NAME).read_bytes() == before
    assert sorted(os.listdir(tmp_path)) == ["pseudo"]


@pytest.mark.slow
def test_a_killed_overwrite_leaves_the_earlier_folder_whole(tiny_endovis_run, synthetic_data_dir,
                                                           tmp_path, repo_root, kill_when):
    """SIGKILL of ``pseudo_label --overwrite`` while it writes maps: the earlier folder is as
    it was (index and files), the new maps sit only in the dead writer's partial sibling, and
    that sibling is what the next writer removes."""
    import socket
    import subprocess
    import sys

    from ssl_pose import folders

    folder = tmp_path / "pseudo"
    folder.mkdir()
    earlier = pseudo_labels.PseudoLabel("endovis", "train", 1, 3, "/x.png", 900.0,
                                        pseudo_labels.map_file_name("train", 1, 3))
    pseudo_labels.write_index(str(folder), [earlier], (8, 10, 9), (8, 10), {"rule": "paper"})
    def contents():
        return {str(p.relative_to(folder)): p.read_bytes()
                for p in folder.rglob("*") if p.is_file()}

    before = contents()
    child = subprocess.Popen(
        [sys.executable, "-m", "experiments.pseudo_label", f"--checkpoint={tiny_endovis_run}",
         f"--output={folder}", "--overwrite", "--profile=smoke", "--batch_size=1",
         "--multi_threshold=0", "--single_threshold=0"],
        cwd=repo_root, env={**os.environ, "SSL_POSE_DATA_DIR": synthetic_data_dir},
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    partial = tmp_path / f"pseudo.partial-{socket.gethostname()}-{child.pid}"
    kill_when(child, lambda: partial.is_dir() and any(partial.glob("maps/*/*.f16.zlib")))
    assert contents() == before
    assert folders.remove_dead_leftovers(str(folder)) == [str(partial)]
    assert sorted(os.listdir(tmp_path)) == ["pseudo"]


def test_a_folder_of_other_files_is_not_replaced(tmp_path):
    from ssl_pose.pseudo_labelling import check_output_folder

    check_output_folder(str(tmp_path / "absent"))
    (tmp_path / "empty").mkdir()
    check_output_folder(str(tmp_path / "empty"))
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep")
    with pytest.raises(ValueError, match=r"mine holds files but no pseudo_labels.json: not a "
                                         r"pseudo-label folder"):
        check_output_folder(str(tmp_path / "mine"))
