"""The one command (``fallmace``, ``python -m fallmace``) and the full-body controllers by name."""

import subprocess
import sys

import pytest

from fallmace.apps.main import COMMANDS, main


def test_fallmace_help_lists_every_command_and_refuses_an_unknown_one(capsys):
    main(["--help"])
    text = capsys.readouterr().out
    names = ("train", "eval", "finetune", "ppo", "reflex", "merge-reflex", "filmstrips", "deploy-sim", "export-onnx")
    for name in names:
        assert f"\n  {name} " in text, name
    assert set(COMMANDS) == set(names)
    with pytest.raises(SystemExit, match="unknown command 'trian'"):
        main(["trian"])


def test_python_m_fallmace_runs_a_command_s_help():
    out = subprocess.run([sys.executable, "-m", "fallmace", "reflex", "--help"], capture_output=True, text=True,
                         check=True).stdout
    assert "--population" in out and "--resume" in out


def test_controllers_by_name_are_checked_before_any_fall(scene):
    from fallmace.evaluation.controllers import Subject, parse_controllers

    subject = Subject(spec=scene.spec, scene=scene, kin=None, gravity=9.8, robot="bioloidgp")  # no MACE run
    got = parse_controllers("ppo:robot,ppo:robot:any,reflex:robot", subject)
    assert [c.name for c in got] == ["unplanned", "joint", "joint2", "reflex"]  # Unplanned always first
    assert [c.source for c in got[1:]] == ["robot", "robot:any", "robot"]
    for text, message in (("unplanned,dp", "dp needs a MACE run"), ("mace", "needs a MACE run"),
                          ("ppo", "ppo needs its run"), ("walk", "unknown controller 'walk'"),
                          ("reflex:/nowhere", "reflex:/nowhere")):
        with pytest.raises(ValueError, match=message):
            parse_controllers(text, subject)
