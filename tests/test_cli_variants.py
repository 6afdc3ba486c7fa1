"""``fsbench variants list / show / xml``."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
from click.testing import CliRunner

from fsbench.cli import cli, main
from fsbench.errors import UnknownNameError
from fsbench.variants import all_variants, get_variant, list_variants, make_model, variant_xml


def invoke(*args: str):
    return CliRunner().invoke(cli, ["variants", *args])


def run_main(capsys, *args: str) -> tuple[int, str, str]:
    """The console entry point, as the ``fsbench`` script runs it: (exit code, stdout, stderr)."""
    try:
        main(["variants", *args])
        code = 0
    except SystemExit as exc:
        code = exc.code
    out = capsys.readouterr()
    return code, out.out, out.err


def test_help():
    result = invoke("--help")
    assert result.exit_code == 0
    for command in ("list", "show", "xml"):
        assert command in result.stdout


def test_list_all():
    result = invoke("list")
    assert result.exit_code == 0, result.output
    lines = result.stdout.splitlines()
    assert lines[:-1] == [v.key for v in all_variants()] and len(lines) == 154
    assert "Hopper/massinc-200-torsogeom" in lines
    assert lines[-1] == "153 variants: Hopper 36, HalfCheetah 53, Walker2d 64"


@pytest.mark.parametrize(
    ("args", "env", "category", "summary"),
    [
        (["--env", "Hopper"], "Hopper", None, "36 variants: Hopper 36"),
        (["--env", "walker2d"], "Walker2d", None, "64 variants: Walker2d 64"),  # case-insensitive
        (["--category", "friction"], None, "friction", "12 variants: Hopper 4, HalfCheetah 0, Walker2d 8"),
        (["--category", "length"], None, "length", "21 variants: Hopper 6, HalfCheetah 6, Walker2d 9"),
        (["--env", "HalfCheetah", "--category", "joint"], "HalfCheetah", "joint", "12 variants: HalfCheetah 12"),
    ],
)
def test_list_filters(args, env, category, summary):
    result = invoke("list", *args)
    assert result.exit_code == 0, result.output
    lines = result.stdout.splitlines()
    assert lines[:-1] == [v.key for v in list_variants(env, category)]
    assert all((env is None or k.startswith(env + "/")) and (category is None or f"/{category}" in k) for k in lines[:-1])
    assert lines[-1] == summary


def test_list_empty_and_quiet():
    result = invoke("list", "--env", "HalfCheetah", "--category", "friction")
    assert result.exit_code == 0
    assert result.stdout == "0 variants: HalfCheetah 0 (HalfCheetah has no friction variants; it has mass, joint, length)\n"
    result = invoke("list", "--category", "friction", "-q")
    assert result.stdout.splitlines() == [v.key for v in list_variants(category="friction")]


def test_list_unknown_env(capsys):
    result = invoke("list", "--env", "Hoper")
    assert result.exit_code != 0 and isinstance(result.exception, UnknownNameError)
    code, out, err = run_main(capsys, "list", "--env", "Hoper")
    assert code == 2 and out == ""
    assert err == "Error: unknown env 'Hoper'. Did you mean 'Hopper'? Valid choices: HalfCheetah, Hopper, Walker2d.\n"


def test_list_unknown_category(capsys):
    code, out, err = run_main(capsys, "list", "--category", "frction")
    assert code == 2 and out == ""
    assert "unknown category 'frction'. Did you mean 'friction'?" in err
    assert "Valid choices: friction, joint, length, mass." in err


def test_show_mass_variant(capsys):
    code, out, err = run_main(capsys, "show", "fsbench/HalfCheetah-massinc-300-head-v0")
    assert code == 0, err
    fields = dict(line.split(":", 1) for line in out.splitlines()[:9])
    fields = {k.strip(): v.strip() for k, v in fields.items()}
    assert fields == {
        "variant": "HalfCheetah/massinc-300-head",
        "env": "HalfCheetah (Gymnasium HalfCheetah-v5)",
        "category": "mass",
        "kind": "massinc (increase)",
        "percent": "300%",
        "factor": "x4",
        "part": "head",
        "mujoco": "geom 'head' (body 'torso')",
        "gym id": "fsbench/HalfCheetah-massinc-300-head-v0",
    }
    assert "  geom head mass: 1.58745 kg -> 6.34979 kg\n" in out
    assert "  body torso mass: 6.25021 kg -> 11.0126 kg\n" in out
    # Any spelling parse_variant accepts gives the same output.
    for spelling in ("HalfCheetah/massinc-300-head", "HalfCheetah-massinc-300-head"):
        assert run_main(capsys, "show", spelling) == (0, out, "")


def test_show_joint_and_length_variants():
    result = invoke("show", "Hopper/jointdec-50-footjoint")
    assert result.exit_code == 0, result.output
    assert "joint 'foot_joint' (body 'foot')" in result.stdout
    assert "joint foot_joint range: -45, 45 deg -> -22.5, 22.5 deg" in result.stdout
    assert "joint foot_joint range width: 90 deg -> 45 deg" in result.stdout
    result = invoke("show", "Walker2d/lengthinc-200-footgeom")
    assert result.exit_code == 0, result.output
    assert "geom foot_geom length: 0.2 m -> 0.6 m" in result.stdout and "body foot mass:" in result.stdout


def test_show_unknown_id(capsys):
    result = invoke("show", "Hopper/massinc-200-torsogem")
    assert result.exit_code != 0 and isinstance(result.exception, UnknownNameError)
    code, out, err = run_main(capsys, "show", "Hopper/massinc-200-torsogem")
    assert code == 2 and out == ""
    assert err.startswith("Error: unknown Hopper variant 'massinc-200-torsogem'. Did you mean 'massinc-200-torsogeom'")
    assert "fsbench variants list --env Hopper" in err
    code, _, err = run_main(capsys, "show", "Hoper/massinc-200-torsogeom")
    assert code == 2 and "Did you mean 'Hopper/massinc-200-torsogeom'" in err


def test_xml(tmp_path, capsys):
    spec = get_variant("HalfCheetah", "lengthinc-50-head")
    result = invoke("xml", spec.gym_id)
    assert result.exit_code == 0 and result.stdout == variant_xml(spec)
    out = tmp_path / "sub" / "cheetah.xml"
    code, stdout, err = run_main(capsys, "xml", spec.key, "--out", str(out))
    assert code == 0 and stdout == "" and str(out) in err
    assert out.read_text() == variant_xml(spec)
    model = mujoco.MjModel.from_xml_path(str(out))
    np.testing.assert_array_equal(model.geom_size, make_model(spec).geom_size)
    code, _, err = run_main(capsys, "xml", "HalfCheetah/lengthinc-50-heed")
    assert code == 2 and "Did you mean 'lengthinc-50-head'" in err
