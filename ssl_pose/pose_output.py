"""The output folder of ``experiments.predict``: its marker, chunks and assembled pose files.

Layout of a folder ``DIR``:

- ``DIR/predict.json``: the marker (``MARKER``), written before the first frame: the command
  and the settings that fix the poses (``settings``). ``--overwrite`` removes only a marked
  folder's own files (``own_files``), and ``--resume`` continues only a marked folder of the
  same settings.
- ``DIR/chunks/AAAAAA-BBBBBB.json``: frames A to B (0-based, both included) as they were
  predicted: ``{"first", "last", "frames": [frame entry], "skipped": [skipped entry]}``, each
  written to a temporary file and renamed, so a chunk is whole or absent. Chunk k covers frames
  ``k * chunk_size`` to ``(k + 1) * chunk_size - 1`` (the last one up to the last frame).
  ``DIR/chunks/AAAAAA-BBBBBB.avi``: the chunk's overlay frames (MJPG), with
  ``--overlay_video``, renamed into place before the chunk's JSON.
- ``DIR/poses.json``, ``DIR/poses.csv``, ``DIR/skipped.csv``: assembled from the chunks at the
  end (``assemble``), each written atomically.

A frame entry is a frame of ``ssl_pose.predictions``' schema: ``frame`` (index), ``image_path``
(the frame file, None for a video), ``frame_size`` [height, width], ``tv``, ``tv_band`` and
``instruments``, each with ``joints``, ``score`` and ``map_value`` (per joint: the raw output
map of the joint's channel at the network-input pixel nearest to the joint, None for a joint
not found). A skipped entry: ``frame``, ``image_path``, ``reason``.

With smoothing (``assemble(window=N)``) each instrument gains ``track`` (its identity across
frames, ``ssl_pose.tracking.assign_tracks``) and ``joints_raw`` (the per-frame positions), and
``joints`` holds the positions smoothed along the track (``tracking.smooth_tracks``); the CSV
gains the columns ``track``, ``x_raw``, ``y_raw``.
"""
from __future__ import annotations

import csv
import io
import os
import re

import numpy as np

from ssl_pose import config
from ssl_pose.jsonfile import read_json, write_json
from ssl_pose.predictions import joint_values, predictions_file
from ssl_pose.run_lock import nearest_existing
from ssl_pose.video import VideoWriter

MARKER = "predict.json"
COMMAND = "experiments.predict"
CHUNKS = "chunks"
POSES_JSON, POSES_CSV, SKIPPED_CSV = "poses.json", "poses.csv", "skipped.csv"
_CHUNK_NAME = re.compile(r"^(\d{6})-(\d{6})\.(json|avi)$")
_LEFTOVER = re.compile(r"^\d{6}(-\d{6})?(\..*\.tmp|\.partial\.avi)$")
CSV_COLUMNS = ("frame", "image_path", "tv", "tv_band", "instrument", "score", "joint", "x", "y",
               "map_value")
SMOOTH_COLUMNS = ("track", "x_raw", "y_raw")


def chunk_name(first: int, last: int, extension: str = "json") -> str:
    return f"{first:06d}-{last:06d}.{extension}"


def is_marked(folder: str) -> bool:
    """Whether ``folder`` holds this command's marker."""
    return (read_json(os.path.join(folder, MARKER)) or {}).get("command") == COMMAND


def recorded_settings(folder: str) -> dict:
    """The settings this command's marker in ``folder`` records; {} without such a marker."""
    marker = read_json(os.path.join(folder, MARKER)) or {}
    return (marker.get("settings") or {}) if marker.get("command") == COMMAND else {}


def own_files(folder: str) -> list[str]:
    """The files of a marked ``folder`` this command writes: the marker, the pose files, the
    chunks and their leftovers, and the overlay video the marker names if it lies inside."""
    names = [MARKER, POSES_JSON, POSES_CSV, SKIPPED_CSV]
    paths = [os.path.join(folder, n) for n in names]
    chunks = os.path.join(folder, CHUNKS)
    if os.path.isdir(chunks):
        paths += [os.path.join(chunks, n) for n in sorted(os.listdir(chunks))
                  if _CHUNK_NAME.match(n) or _LEFTOVER.match(n)]
    overlay = recorded_settings(folder).get("overlay_video")
    if overlay and os.path.dirname(os.path.abspath(overlay)) == os.path.abspath(folder):
        paths.append(overlay)
    return [p for p in paths if os.path.isfile(p)]


def check_folder(folder: str, overwrite: bool, resume: bool) -> None:
    """ValueError naming ``folder`` unless it may be written: absent or empty; with
    ``overwrite`` or ``resume`` a marked folder (only its own files are ever removed); and its
    place writable."""
    if os.path.exists(folder) and not os.path.isdir(folder):
        raise ValueError(f"--output={folder} is a file, not a folder")
    if os.path.isdir(folder) and os.listdir(folder):
        if not is_marked(folder):
            raise ValueError(f"--output={folder} holds files but no {MARKER}: not a folder this "
                             "command wrote, so nothing in it is replaced; name another --output")
        if not (overwrite or resume):
            raise ValueError(f"--output={folder} holds the poses of an earlier run: pass "
                             "--resume to continue it or --overwrite to replace its files")
    existing = nearest_existing(folder)
    if not os.path.isdir(existing):
        raise ValueError(f"--output={folder} lies under {existing}, a file, not a folder")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise ValueError(f"--output={folder}: {existing} is not writable")


def remove_own_files(folder: str) -> int:
    """Removes ``own_files(folder)`` and the chunks folder when that leaves it empty; returns
    the number of files removed."""
    files = own_files(folder)
    for path in files:
        os.remove(path)
    chunks = os.path.join(folder, CHUNKS)
    if os.path.isdir(chunks) and not os.listdir(chunks):
        os.rmdir(chunks)
    return len(files)


def changed_settings(folder: str, settings: dict) -> dict:
    """``{name: (recorded, given)}`` of the settings that differ from the marker's."""
    recorded = recorded_settings(folder)
    return {k: (recorded.get(k), v) for k, v in settings.items() if recorded.get(k) != v}


def write_marker(folder: str, settings: dict) -> None:
    """Creates ``folder`` and its chunks folder and writes the marker with ``settings``."""
    os.makedirs(os.path.join(folder, CHUNKS), exist_ok=True)
    write_json(os.path.join(folder, MARKER), {"command": COMMAND, "settings": settings})


def remove_leftovers(folder: str) -> None:
    """Removes the temporary files a killed run left in the chunks folder."""
    chunks = os.path.join(folder, CHUNKS)
    for name in os.listdir(chunks) if os.path.isdir(chunks) else ():
        if _LEFTOVER.match(name):
            os.remove(os.path.join(chunks, name))


def written_chunks(folder: str) -> list[tuple[int, int]]:
    """``(first, last)`` of the chunks written, in order, up to the first gap."""
    chunks = os.path.join(folder, CHUNKS)
    found = sorted((int(m[1]), int(m[2])) for m in map(_CHUNK_NAME.match, os.listdir(chunks)
                   if os.path.isdir(chunks) else ()) if m and m[3] == "json")
    contiguous, expected = [], 0
    for first, last in found:
        if first != expected:
            break
        contiguous.append((first, last))
        expected = last + 1
    return contiguous


class ChunkWriter:
    """Collects the frames from ``start`` (a chunk boundary) on, in order, and writes each
    chunk when its last frame arrives (``add``) or the input ends (``finish``).

    ``overlay_fps``: write each chunk's overlay frames too (``add``'s ``overlay``), at this
    frame rate; None for no overlay.
    """

    def __init__(self, folder: str, chunk_size: int, start: int,
                 overlay_fps: float | None = None):
        self.folder, self.chunk_size, self.overlay_fps = folder, chunk_size, overlay_fps
        self.chunks = os.path.join(folder, CHUNKS)
        self._first, self._last = start, start - 1
        self._frames, self._skipped, self._writer = [], [], None
        self.written = 0

    def add(self, index: int, entry: dict | None, skipped: dict | None = None,
            overlay: np.ndarray | None = None) -> None:
        """Frame ``index``: its frame ``entry``, or its ``skipped`` entry; ``overlay`` its
        drawn BGR frame (with ``overlay_fps``)."""
        if entry is not None:
            self._frames.append(entry)
        if skipped is not None:
            self._skipped.append(skipped)
        if overlay is not None and self.overlay_fps is not None:
            if self._writer is None:
                self._writer = VideoWriter(
                    os.path.join(self.chunks, f"{self._first:06d}.partial.avi"),
                    self.overlay_fps, "MJPG")
            self._writer.write(overlay)
        self._last = index
        if (index + 1) % self.chunk_size == 0:
            self._write()

    def finish(self) -> None:
        """Writes the frames of a last, shorter chunk, if any."""
        if self._last >= self._first:
            self._write()

    def _write(self) -> None:
        if self.overlay_fps is not None:
            target = os.path.join(self.chunks, chunk_name(self._first, self._last, "avi"))
            if self._writer is not None:
                self._writer.close()
                os.replace(self._writer.path, target)
        write_json(os.path.join(self.chunks, chunk_name(self._first, self._last)),
                   {"first": self._first, "last": self._last, "frames": self._frames,
                    "skipped": self._skipped}, indent=None)
        self.written += 1
        self._first, self._frames, self._skipped, self._writer = self._last + 1, [], [], None


def read_chunks(folder: str) -> tuple[list[dict], list[dict], list[str]]:
    """(frame entries, skipped entries, overlay segment paths that exist) of the written
    chunks, in frame order."""
    frames, skipped, segments = [], [], []
    for first, last in written_chunks(folder):
        chunk = read_json(os.path.join(folder, CHUNKS, chunk_name(first, last)))
        frames += chunk["frames"]
        skipped += chunk["skipped"]
        segment = os.path.join(folder, CHUNKS, chunk_name(first, last, "avi"))
        if os.path.isfile(segment):
            segments.append(segment)
    return frames, skipped, segments


def keypoints_of(frame: dict, spec: config.DatasetSpec, field: str = "joints") -> np.ndarray:
    """A frame entry's instruments as float64 ``(I, J, 2)`` frame pixels, NaN = not found."""
    out = np.full((len(frame["instruments"]), spec.num_joints, 2), np.nan)
    for i, instrument in enumerate(frame["instruments"]):
        for j, name in enumerate(spec.joint_names):
            if instrument[field][name] is not None:
                out[i, j] = instrument[field][name]
    return out


def smoothed(frames: list[dict], spec: config.DatasetSpec, window: int) -> list[dict]:
    """Frame entries with ``track``, ``joints_raw`` and ``joints`` smoothed over ``window``
    frames along each track (module docstring)."""
    from ssl_pose import tracking

    raw = [keypoints_of(f, spec) for f in frames]
    tracks = tracking.assign_tracks(raw)
    smooth = tracking.smooth_tracks(raw, tracks, window)
    out = []
    for frame, ids, poses in zip(frames, tracks, smooth):
        instruments = [{**inst, "joints": joint_values(p, spec), "joints_raw": inst["joints"],
                        "track": int(t)} for inst, t, p in zip(frame["instruments"], ids, poses)]
        out.append({**frame, "instruments": instruments})
    return out


def csv_rows(frames: list[dict], spec: config.DatasetSpec, smooth: bool) -> list[list]:
    """One row per frame, instrument and joint (``CSV_COLUMNS``, and ``SMOOTH_COLUMNS`` when
    ``smooth``); a missing joint has empty x, y and map value; a frame without instruments
    one row with empty instrument and joint fields, so that every frame's TV is listed."""
    blank = lambda v: "" if v is None else v  # noqa: E731
    rows = []
    for f in frames:
        head = [f["frame"], blank(f["image_path"]), f["tv"], f["tv_band"]]
        if not f["instruments"]:
            rows.append(head + [""] * (len(CSV_COLUMNS) - 4 + (len(SMOOTH_COLUMNS) if smooth
                                                              else 0)))
        for i, inst in enumerate(f["instruments"]):
            for name in spec.joint_names:
                xy, value = inst["joints"][name], inst["map_value"][name]
                row = head + [i, inst["score"], name, *(xy or ("", "")), blank(value)]
                if smooth:
                    row += [inst["track"], *(inst["joints_raw"][name] or ("", ""))]
                rows.append(row)
    return rows


def write_csv(path: str, header, rows) -> None:
    """Writes a CSV file atomically (a temporary file in the same folder, then renamed)."""
    text = io.StringIO()
    writer = csv.writer(text, lineterminator="\n")
    writer.writerow(header)
    writer.writerows(rows)
    tmp = f"{path}.{os.getpid()}.tmp"
    with open(tmp, "w", encoding="utf-8", newline="") as f:
        f.write(text.getvalue())
    os.replace(tmp, path)


def assemble(folder: str, spec: config.DatasetSpec, window: int, header: dict
             ) -> tuple[list[dict], list[dict], list[str]]:
    """Writes poses.json (``header`` in its head, then ``frames_read``: the frames predicted
    and skipped), poses.csv and skipped.csv from the chunks, the poses smoothed over ``window``
    frames when ``window`` > 0; returns (frames, skipped, overlay segments) as ``read_chunks``,
    the frames smoothed."""
    frames, skipped, segments = read_chunks(folder)
    if window:
        frames = smoothed(frames, spec, window)
    write_json(os.path.join(folder, POSES_JSON),
               predictions_file(spec, frames, **header, frames_read=len(frames) + len(skipped),
                                skipped=skipped), indent=1)
    write_csv(os.path.join(folder, POSES_CSV),
              CSV_COLUMNS + (SMOOTH_COLUMNS if window else ()), csv_rows(frames, spec,
                                                                         bool(window)))
    write_csv(os.path.join(folder, SKIPPED_CSV), ("frame", "image_path", "reason"),
              [[s["frame"], s["image_path"] or "", s["reason"]] for s in skipped])
    return frames, skipped, segments

