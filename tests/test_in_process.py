"""Commands run in this interpreter (``ssl_pose.reproduction.in_process``): the flags of each
call parsed afresh beside flags of the same names defined elsewhere, the exit status a child
process would give, and the table runner's switch to it."""
import sys
import textwrap

import pytest
from absl import flags

from ssl_pose.reproduction import in_process, profiles, runs

FLAGS = flags.FLAGS
# A command module: main records what it saw and ends as --inproc_end says.
COMMAND = textwrap.dedent('''
    from absl import app, flags
    FLAGS = flags.FLAGS
    seen = []

    def define_flags():
        flags.DEFINE_string("inproc_shared", "command default", "Also defined by the test.")
        flags.DEFINE_integer("inproc_status", 0, "Exit status main returns.")
        flags.DEFINE_string("inproc_end", "return", "return, usage, exit or crash.")

    def main(argv):
        seen.append((list(argv), FLAGS.inproc_shared, FLAGS.inproc_status))
        if FLAGS.inproc_end == "usage":
            raise app.UsageError("--inproc_shared is not usable")
        if FLAGS.inproc_end == "exit":
            raise SystemExit("stopped with a message")
        if FLAGS.inproc_end == "crash":
            raise RuntimeError("the command broke")
        return FLAGS.inproc_status or None
''')
NAMES = {"inproc_shared", "inproc_status", "inproc_end"}


@pytest.fixture
def command(tmp_path, monkeypatch):
    """The module name of COMMAND, importable; a flag ``inproc_shared`` (value "outside")
    defined by this test beside it, removed after."""
    (tmp_path / "inproc_command.py").write_text(COMMAND)
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.delitem(sys.modules, "inproc_command", raising=False)
    flags.DEFINE_string("inproc_shared", "outside", "The test's flag of a shared name.")
    yield "inproc_command"
    for name in NAMES & set(FLAGS):
        delattr(FLAGS, name)
    sys.modules.pop("inproc_command", None)


def test_each_call_parses_its_own_flags_and_leaves_the_others_as_they_were(command):
    was_parsed = FLAGS.is_parsed()
    outside = FLAGS["inproc_shared"]
    assert in_process.run_command(command, ["--inproc_shared=given", "--inproc_status=4"]) == 4
    assert in_process.run_command(command, []) == 0  # defaults again, not the last call's
    assert sys.modules[command].seen == [([command], "given", 4),
                                         ([command], "command default", 0)]
    assert FLAGS["inproc_shared"] is outside and outside.value == "outside"
    assert not {"inproc_status", "inproc_end"} & set(FLAGS)
    assert FLAGS.find_module_defining_flag("inproc_shared") == __name__
    assert FLAGS.is_parsed() == was_parsed


@pytest.mark.parametrize("args, status, stderr", [
    (["--inproc_end=usage"], 1, "inproc_command: --inproc_shared is not usable"),
    (["--inproc_end=exit"], 1, "stopped with a message"),
    (["--inproc_end=crash"], 1, "RuntimeError: the command broke"),
    (["--inproc_bogus=1"], 1, "FATAL Flags parsing error: Unknown command line flag "
                              "'inproc_bogus'"),
])
def test_exit_status_and_message_are_a_child_processs(command, capsys, args, status, stderr):
    assert in_process.run_command(command, args) == status
    assert stderr in capsys.readouterr().err
    assert FLAGS["inproc_shared"].value == "outside" and "inproc_end" not in FLAGS


def test_extra_arguments_reach_main(command):
    in_process.run_command(command, ["extra"])
    assert sys.modules[command].seen == [([command, "extra"], "command default", 0)]


def test_the_runner_runs_its_steps_in_process_when_asked(tmp_path, monkeypatch):
    calls = []
    monkeypatch.setattr(in_process, "run_command",
                        lambda module, args: calls.append((module, args)) or 5)
    runner = runs.Runner(str(tmp_path), runs.DataConfig(profiles.get_profile("smoke")),
                         in_process=True)
    spec = runs.run("v", "endovis")
    with pytest.raises(runs.CommandError, match="training of run .* failed with exit code 5"):
        runner.train(spec)
    ((module, args),) = calls
    assert module == runs.TRAIN_MODULE
    assert f"--model_dir={runner.resolve(spec).directory}" in args
    assert args == runs.command_argv(runs.TRAIN_MODULE, runner.resolve(spec).train_flags)[3:]


def test_an_in_process_runner_takes_no_interpreter_or_environment(tmp_path):
    data = runs.DataConfig(profiles.get_profile("smoke"))
    with pytest.raises(ValueError, match=r"in this interpreter: python='/bin/py' and env=None"):
        runs.Runner(str(tmp_path), data, python="/bin/py", in_process=True)
    with pytest.raises(ValueError, match=r"env=\{'A': '1'\} do not apply"):
        runs.Runner(str(tmp_path), data, env={"A": "1"}, in_process=True)


def test_the_train_command_beside_the_tables_commands_flags_of_the_same_names(capsys):
    from experiments import tables as tables_command

    before = set(FLAGS)
    tables_command.define_flags()  # --profile, --data_root, --endovis_labels: train's too
    profile = FLAGS["profile"]
    try:
        assert in_process.run_command(runs.TRAIN_MODULE, ["--profile=smoke",
                                                          "--dataset=kitti"]) == 1
        assert "FATAL Flags parsing error: flag --dataset=kitti: value should be one of" \
            in capsys.readouterr().err
        assert FLAGS["profile"] is profile and profile.value == "quick"
        assert "dataset" not in FLAGS and "results_dir" in FLAGS
    finally:
        for name in set(FLAGS) - before:
            delattr(FLAGS, name)
