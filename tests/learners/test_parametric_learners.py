"""Every learner with parameters: drawn per episode, labelled (x, p), from a TOML (issue 11, item 1)."""

import subprocess
import sys

import numpy as np
import pytest

from ampc.run.config import default_toml, load_config, parse_config
from ampc.data import Dataset, parameter_rng, sample_parameters
from ampc.errors import AmpcError
from ampc.run.build import build_teacher
from ampc.learn import TrainConfig
from ampc.learners.bc import behaviour_cloning
from ampc.learners.config import DataConfig
from ampc.falsifier import falsify
from ampc.learners.perturbed import PerturbConfig, perturbed_behaviour_cloning
from ampc.ocp import OCP, OCPError, Parameter
from ampc.plants.bicycle import make_bicycle
from ampc.policy import Policy, load_policy
from ampc.teacher import MPCConfig, MPCTeacher

V_R = (Parameter("v_r", 0.5, 1.5, "m/s"),)

TOML = """
name = "tiny-vr"
learner = "dagger"
plant = "bicycle"
seed = 0

[parameters]
v_r = {v_r}

[ocp]
horizon = 10

[mpc]
jit = false  # interpreted: 240 labels cost less than compiling a parametric OCP of its own

[data]
chunk_episodes = 3
validation_fraction = 0.25

[dagger]
d0_episodes = 6
iterations = 1
episodes_per_iteration = 3
steps = 20
evaluate_every = 1

[policy]
hidden = [16, 16]

[train]
epochs = 3
batch_size = 64

[evaluation]
episodes_inside = 2
episodes_outside = 2
episodes_outside_parameters = 2
steps = 20
timing_samples = 5
"""


def _cli(*args, ok=True):
    proc = subprocess.run([sys.executable, "-m", "ampc.cli", *map(str, args)], capture_output=True, text=True,
                          timeout=600)
    assert (proc.returncode == 0) == ok, proc.stderr[-3000:]
    return proc


def _toml(tmp_path, name="vr", v_r="[0.5, 1.5]"):
    path = tmp_path / f"{name}.toml"
    path.write_text(TOML.format(v_r=v_r))
    return path


@pytest.fixture(scope="module")
def dagger_run(tmp_path_factory):  # its tests share one worker (xdist_group "parametric-dagger")
    tmp = tmp_path_factory.mktemp("dagger-vr")
    config = _toml(tmp)
    run = tmp / "run"
    _cli("dagger", "--config", config, "--out", run, "--workers", "1", "--quiet")
    return config, run


def _per_episode(table):
    it, ep = table.column("iteration").to_numpy(), table.column("episode").to_numpy()
    v = table.column("v_r").to_numpy()
    return {key: v[(it == key[0]) & (ep == key[1])] for key in set(zip(it.tolist(), ep.tolist()))}


@pytest.mark.xdist_group("parametric-dagger")
def test_dagger_with_v_r_from_a_toml(dagger_run):
    config, run = dagger_run
    ds = Dataset.open(run / "data")
    assert ds.parameter_names == ["v_r"]
    assert ds.parameters[0]["low"] == 0.5 and ds.parameters[0]["high"] == 1.5
    table = ds.table()
    groups = _per_episode(table)
    assert len(groups) == 6 + 3  # D0 and one iteration
    firsts = []
    for values in groups.values():
        assert np.all(values == values[0])  # constant in the episode
        assert 0.5 <= values[0] <= 1.5
        firsts.append(values[0])
    assert len(set(firsts)) == len(firsts)  # drawn per episode
    # D0's episodes drew theirs from the parameters' own seeded stream
    d0 = [groups[(0, e)][0] for e in range(6)]
    np.testing.assert_array_equal(d0, sample_parameters(load_config(config).parameters, 6, parameter_rng(0))[:, 0])
    # each label is the teacher's at (x, p), and the plant was simulated with the episode's v_r
    teacher = build_teacher(load_config(config))
    states, params, controls = ds.parameter_arrays(successful_only=False)
    pick = np.arange(0, len(states), 17)
    np.testing.assert_allclose(teacher.label(states[pick], params[pick]).controls, controls[pick], atol=1e-9)
    d0_rows = np.flatnonzero((table.column("iteration").to_numpy() == 0) & (table.column("episode").to_numpy() == 1))
    x, u, v = states[d0_rows], controls[d0_rows], params[d0_rows[0], 0]
    np.testing.assert_allclose(make_bicycle(v_r=v).step(x[:-1], u[:-1]), x[1:], atol=1e-12)
    # the policy takes (x, p)
    policy = load_policy(run / "iterations" / "it01" / "policy")
    assert policy.spec.parameter_names == ("v_r",) and policy.spec.parameter_ranges == ((0.5, 1.5),)
    assert policy.act(states[:3], params[:3]).shape == (3, 2)


@pytest.mark.xdist_group("parametric-dagger")
def test_a_data_set_with_other_parameters_is_refused(dagger_run, tmp_path):
    _, run = dagger_run
    other = _toml(tmp_path, "other", "[0.5, 2.0]")
    proc = _cli("train", "--config", other, "--set", "learner=bc", "--data", run / "data", "--out", tmp_path / "bc",
                ok=False)
    err = proc.stderr.strip()
    assert "parameter 'v_r' has the range [0.5, 1.5] in the data set but [0.5, 2.0] in the config" in err
    assert "Traceback" not in err and len(err.splitlines()) == 1


def test_the_parameters_table(tmp_path):
    cfg = load_config(_toml(tmp_path))
    assert cfg.parameters == (Parameter("v_r", 0.5, 1.5),)
    assert parse_config(cfg.to_dict()).parameters == cfg.parameters  # round trip
    with_unit = parse_config({"parameters": {"v_r": {"low": 0.5, "high": 1.5, "unit": "m/s"}}})
    assert with_unit.parameters[0].unit == "m/s"
    assert parse_config(with_unit.to_dict()) == with_unit
    assert "parameters" not in parse_config({}).to_dict()  # a config without: as before
    assert "[parameters]" in default_toml() and "[parameters]" in _cli("config", "show").stdout
    for value, message in (("[1.5, 0.5]", r"range \[1.5, 0.5\] is empty or inverted"),
                           ("[1.0, 1.0]", r"range \[1.0, 1.0\] is empty or inverted"),
                           ("[1.0]", "a range is \\[low, high\\]"),
                           ('["a", 1]', "parameters.v_r.low")):
        with pytest.raises(AmpcError, match=message) as err:
            load_config(_toml(tmp_path, "bad", value))
        assert "\n" not in str(err.value)
    with pytest.raises(AmpcError, match="a teacher given as module:function declares its own"):
        parse_config({"teacher": "mod:fn", "parameters": {"v_r": [0.5, 1.5]}})


def test_a_parameter_the_plant_does_not_have_is_one_line(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text(TOML.format(v_r="[0.5, 1.5]").replace("v_r =", "wheelbase ="))
    with pytest.raises(OCPError, match="'wheelbase'"):
        build_teacher(load_config(path))
    proc = _cli("dagger", "--config", path, "--out", tmp_path / "run", "--workers", "1", "--quiet", ok=False)
    err = proc.stderr.strip()
    assert "'wheelbase'" in err and "Traceback" not in err and len(err.splitlines()) == 1


@pytest.fixture(scope="module")
def small_teacher():
    return MPCTeacher(OCP(make_bicycle(), horizon=5, parameters=V_R), MPCConfig(solver="ipopt"))


def _policy(plant):
    return Policy.from_plant(plant, hidden=(8,), parameter_names=["v_r"], parameter_ranges=[(0.5, 1.5)])


def test_bc_and_perturbed_bc_label_x_with_p(tmp_path, small_teacher):
    plant = small_teacher.plant
    train = TrainConfig(epochs=1, batch_size=16)
    bc_data = Dataset.create(tmp_path / "bc", plant, parameters=V_R)
    data = DataConfig(episodes=4, steps=5, chunk_episodes=2)
    result = behaviour_cloning(small_teacher, data, dataset=bc_data, policy=_policy(plant), train_config=train,
                               seed=2, progress=False)
    assert np.isfinite(result.train_loss)
    clean = bc_data.table()
    for values in _per_episode(clean).values():
        assert np.all(values == values[0])
    noisy_data = Dataset.create(tmp_path / "noisy", plant, parameters=V_R)
    perturbed_behaviour_cloning(small_teacher, PerturbConfig(sigma=0.1), data=data, bc_dataset=bc_data,
                                perturbed_dataset=noisy_data, policy=_policy(plant), train_config=train, seed=2)
    xs, ps, _ = bc_data.parameter_arrays(successful_only=False)
    xn, pn, un = noisy_data.parameter_arrays(successful_only=False)
    np.testing.assert_array_equal(pn, ps)  # the parameters are not perturbed
    assert np.abs(xn - xs).min() > 0  # the states are
    np.testing.assert_allclose(small_teacher.label(xn[:4], pn[:4]).controls, un[:4], atol=1e-9)


def test_the_falsifier_draws_parameters_per_candidate(small_teacher):
    plant = small_teacher.plant
    policy = _policy(plant)
    calls = []

    def act(states, params):
        calls.append(params.copy())
        return policy.act(states, params)

    runs = [falsify(act, plant, budget=6, steps=5, rng=np.random.default_rng(4), parameters=V_R) for _ in range(2)]
    first = runs[0]
    assert first.params is not None and first.params.shape == (first.found, 1)
    np.testing.assert_array_equal(first.params, runs[1].params)  # seeded
    assert np.all((first.params >= 0.5) & (first.params <= 1.5))
    drawn = calls[0][:, 0]
    assert len(set(drawn.tolist())) == 6 and all(np.array_equal(c[:, 0], drawn) for c in calls[:5])
    assert set(first.params[:, 0].tolist()) <= set(drawn.tolist())
