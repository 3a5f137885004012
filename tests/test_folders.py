"""Folders written beside their place and renamed in (ssl_pose.folders), and what a killed
writer leaves."""
import os
import socket
import subprocess

from ssl_pose import folders


def dead_pid():
    """The pid of a process that has ended (and been reaped)."""
    child = subprocess.Popen(["true"])
    child.wait()
    return child.pid


def test_partial_folder_is_an_empty_sibling_named_by_host_and_pid(tmp_path):
    target = tmp_path / "labels"
    partial = folders.partial_folder(str(target))
    assert partial == f"{target}.partial-{socket.gethostname()}-{os.getpid()}"
    assert os.listdir(partial) == []
    (tmp_path / "labels.partial-x").mkdir()  # not the name: untouched
    open(os.path.join(partial, "half"), "w").close()
    assert os.listdir(folders.partial_folder(str(target))) == []  # ours again, made empty


def test_replace_folder_swaps_in_the_new_content(tmp_path):
    target = tmp_path / "labels"
    target.mkdir()
    (target / "old.txt").write_text("old")
    new = folders.partial_folder(str(target))
    open(os.path.join(new, "new.txt"), "w").close()
    folders.replace_folder(new, str(target))
    assert sorted(os.listdir(tmp_path)) == ["labels"]
    assert os.listdir(target) == ["new.txt"]


def test_only_the_leftovers_of_dead_writers_of_this_host_are_removed(tmp_path):
    host, dead = socket.gethostname(), dead_pid()
    removed = [f"labels.partial-{host}-{dead}", f"labels.old-{host}-{dead}"]
    kept_dirs = [f"labels.partial-elsewhere-{dead}",  # another host's writer may still run
                 f"labels.partial-{host}-{os.getpid()}",  # this process
                 f"labels.partial-{host}-1",  # a running process
                 f"other.partial-{host}-{dead}",  # another folder's
                 "labels.partial-old", "labels"]
    for name in removed + kept_dirs:
        (tmp_path / name).mkdir()
    (tmp_path / removed[0] / "map.npy").write_bytes(b"x")
    (tmp_path / f"labels.old-{host}-{dead}0").write_text("a file, not a folder")
    assert folders.remove_dead_leftovers(str(tmp_path / "labels")) == [
        str(tmp_path / name) for name in sorted(removed)]
    assert sorted(os.listdir(tmp_path)) == sorted(kept_dirs + [f"labels.old-{host}-{dead}0"])
