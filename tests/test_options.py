"""The registration contract: one typed object, its validation, its files, its users."""

import numpy as np
import pytest

from amr.errors import AmrError, OptionsError
from amr.evaluation.methods import MethodOptions, build_method
from amr.geometry import NotRigidError, check_rigid, make_transform, random_rotation
from amr.options import RegistrationOptions


def test_options_are_validated_once_with_every_problem_named():
    with pytest.raises(OptionsError) as raised:
        RegistrationOptions(steps=-1, hypotheses=99, refine="sgd")
    message = str(raised.value)
    assert "steps:" in message and "hypotheses:" in message and "refine:" in message
    assert isinstance(raised.value, AmrError) and isinstance(raised.value, ValueError)
    with pytest.raises(OptionsError, match="stpes: Extra inputs are not permitted"):
        RegistrationOptions(stpes=3)  # a typo is refused, not ignored
    with pytest.raises(OptionsError, match="voxel_size: Input should be greater than 0"):
        RegistrationOptions(voxel_size=0.0)
    with pytest.raises(OptionsError, match="voxel_size: Input should be a finite number"):
        RegistrationOptions(voxel_size=float("inf"))


def test_init_takes_an_array_and_must_be_rigid():
    rng = np.random.default_rng(3)
    truth = make_transform(random_rotation(rng), [0.5, -1.0, 2.0])
    options = RegistrationOptions(init=truth)
    assert np.array_equal(options.init_matrix, truth) and isinstance(options.init, list)
    scaled = truth.copy()
    scaled[:3, :3] *= 1.01
    with pytest.raises(OptionsError, match="init: .*not a proper rotation"):
        RegistrationOptions(init=scaled)
    with pytest.raises(OptionsError, match="init"):
        RegistrationOptions(init=truth[:3])


def test_one_rigid_check_with_one_tolerance():
    rng = np.random.default_rng(4)
    rotation = random_rotation(rng)
    # float32 round-off (what a trajectory file holds) passes; a 1% scale or a mirror does not
    assert check_rigid(make_transform(rotation.astype(np.float32), [1, 2, 3])).shape == (4, 4)
    for bad in (make_transform(rotation * 1.01, [0, 0, 0]), np.diag([1.0, 1.0, -1.0, 1.0]),
                np.full((4, 4), np.nan)):
        with pytest.raises(NotRigidError):
            check_rigid(bad)


@pytest.mark.parametrize("suffix, text", [
    (".toml", 'steps = 3\nhypotheses = 4\nunit_scale = 0.001\nrefine = "icp"\n'),
    (".yaml", "steps: 3\nhypotheses: 4\nunit_scale: 0.001\nrefine: icp\n"),
])
def test_options_from_a_file_with_flags_taking_precedence(tmp_path, suffix, text):
    path = tmp_path / f"options{suffix}"
    path.write_text(text)
    options = RegistrationOptions.from_file(path)
    assert (options.steps, options.hypotheses, options.unit_scale, options.refine) == (3, 4, 0.001, "icp")
    overridden = RegistrationOptions.from_file(path, steps=1, hypotheses=None)
    assert (overridden.steps, overridden.hypotheses) == (1, 4)  # None: the flag was not given


def test_a_bad_options_file_says_where_and_what(tmp_path):
    typo = tmp_path / "typo.toml"
    typo.write_text("stesp = 3\n")
    with pytest.raises(OptionsError, match="stesp: Extra inputs are not permitted"):
        RegistrationOptions.from_file(typo)
    broken = tmp_path / "broken.toml"
    broken.write_text("steps = = 3\n")
    with pytest.raises(OptionsError, match="broken.toml: not valid TOML"):
        RegistrationOptions.from_file(broken)
    listing = tmp_path / "list.yaml"
    listing.write_text("- 1\n- 2\n")
    with pytest.raises(OptionsError, match="expected a table of options"):
        RegistrationOptions.from_file(listing)
    ini = tmp_path / "options.ini"
    ini.write_text("[options]\nsteps = 3\n")
    with pytest.raises(OptionsError, match="options files are .toml, .yaml/.yml or .json"):
        RegistrationOptions.from_file(ini)
    with pytest.raises(OptionsError, match="cannot read the options file"):
        RegistrationOptions.from_file(tmp_path / "missing.toml")


def test_the_evaluation_method_checks_its_registration_options_through_the_contract():
    # before any bundle is loaded: the misspelt key is refused by RegistrationOptions itself
    with pytest.raises(OptionsError, match="hypotheess: Extra inputs are not permitted"):
        build_method("amr-onnx-5", MethodOptions(extra={"hypotheess": 4}))
    with pytest.raises(OptionsError, match="hypotheses: Input should be less than or equal to 24"):
        build_method("amr-onnx-5", MethodOptions(extra={"hypotheses": 25}))


def test_the_cli_reads_options_from_a_file_and_flags_win(tmp_path):
    import json
    import subprocess
    import sys
    from pathlib import Path

    example = Path(__file__).resolve().parents[1] / "examples" / "bunny"
    config = tmp_path / "options.yaml"
    config.write_text("steps: 2\nhypotheses: 1\nvoxel_size: 0.002\n")
    command = [sys.executable, "-m", "amr.cli", "register", str(example / "source.npy"),
               str(example / "target.npy"), "--config", str(config)]
    done = subprocess.run([*command, "--steps", "1"], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout)
    assert len(result["steps"]) == 2  # X_0 and the one step the flag asked for, not the file's two
    assert result["scale"] == {"voxel_size": 0.002, "strategy": "given", "superpoints": result["scale"]["superpoints"]}
    assert result["hypotheses"]["tried"] == 1
    config.write_text("steps: 2\nvoxel: 0.002\n")
    done = subprocess.run(command, capture_output=True, text=True, timeout=300)
    assert done.returncode == 2 and "voxel: Extra inputs are not permitted" in done.stderr
