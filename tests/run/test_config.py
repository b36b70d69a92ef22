import glob
import subprocess
import sys

import pytest

from ampc.run.config import ExperimentConfig, apply_overrides, load_config, parse_config
from ampc.errors import AmpcError
from ampc.learners.dagger import beta_schedule
from tests.inprocess import run_ampc


def test_report_configs_load_and_match_the_report():
    configs = {c.name: c for c in map(load_config, sorted(glob.glob("configs/report/*.toml")))}
    assert set(configs) == {"bc-400k", "bc-800k", "bc-1400k", "perturbed-800k", "perturbed-1400k", "dagger"}
    assert [configs[n].data.episodes * configs[n].data.steps for n in ("bc-400k", "bc-800k", "bc-1400k")] == [400_000, 800_000, 1_400_000]
    d = configs["dagger"].dagger
    assert (d.d0_episodes * d.steps, d.iterations, d.episodes_per_iteration * d.steps) == (50_000, 10, 10_000)
    assert all(c.policy.hidden == (512, 512) and c.train.epochs == 5 for c in configs.values())


def test_round_trip_through_toml(tmp_path):
    cfg = ExperimentConfig(name="x", learner="dagger").with_updates(dagger={"iterations": 3})
    path = tmp_path / "c.toml"
    path.write_text(cfg.to_toml())
    assert load_config(path) == cfg


@pytest.mark.parametrize("raw, message", [
    ({"learnr": "bc"}, "learnr"), ({"train": {"epochs": 0}}, r"\[train\].*epochs"),
    ({"dagger": {"beta": "sometimes"}}, "beta"), ({"mpc": {"solver": "cplex"}}, r"\[mpc\].*solver"),
    ({"train": {"epochs": "five"}}, "train.epochs"), ({"policy": {"hidden": [64, "x"]}}, "policy.hidden"),
    ({"learner": "boosting"}, "unknown learner"), ({"ocp": {"horizon": 20.5}}, "ocp.horizon"), ({"ocp": {"state_bounds": "loose"}}, "state_bounds"),
])
def test_bad_configs_name_the_key(raw, message):
    with pytest.raises(AmpcError, match=message):
        parse_config(raw)


def test_beta_schedules():
    assert [beta_schedule("first")(i) for i in range(3)] == [1.0, 0.0, 0.0]
    assert [beta_schedule("linear:2")(i) for i in range(4)] == [1.0, 0.5, 0.0, 0.0]
    assert beta_schedule("exponential:0.5")(3) == 0.125


@pytest.mark.parametrize("content, message", [(None, "does not exist"), ("a = [", "not valid TOML"), ("epochs = 3", "epochs")])
def test_bad_config_files_through_cli(tmp_path, content, message):
    path = tmp_path / "c.toml"
    if content is not None:
        path.write_text(content)
    rc, _, err = run_ampc("train", "--config", path, "--out", tmp_path / "r")  # in this process: no 4 s start
    assert rc != 0 and "Traceback" not in err
    assert err.startswith("error:") and message in err


def test_dagger_config_is_refused_by_train(tmp_path):
    rc, _, err = run_ampc("train", "--config", "configs/report/dagger.toml", "--out", tmp_path / "r")
    assert rc != 0 and "ampc dagger" in err


def test_toml_defaults_are_the_library_defaults():
    from ampc.evaluate import EvaluationConfig
    from ampc.learn import TrainConfig
    from ampc.teacher import MPCConfig

    from ampc.learners.dagger import DaggerConfig

    cfg = ExperimentConfig()
    # the tables are the library's own dataclasses: one default, in one place
    assert cfg.mpc == MPCConfig() and cfg.evaluation == EvaluationConfig() and cfg.dagger == DaggerConfig()
    train = cfg.train_config()
    assert train == TrainConfig(seed=0, validation_fraction=0.0)
    # and the TOML written from them parses back to them
    assert parse_config(__import__("tomllib").loads(cfg.to_toml())) == cfg


def test_a_run_written_before_a_defaulted_section_existed_still_matches(tmp_path):
    """Resuming compares parsed configs: a config.toml without a section that now has defaults
    (e.g. one written before [falsify] existed) is the same run; a changed value is not."""
    from ampc.run.config import parse_config
    from ampc.run.experiment import _same_config

    config = parse_config({"name": "x", "learner": "bc", "plant": "bicycle", "train": {"epochs": 3}})
    old = tmp_path / "config.toml"
    old.write_text('name = "x"\nlearner = "bc"\nplant = "bicycle"\n\n[train]\nepochs = 3\n')
    assert _same_config(old, config)
    old.write_text('name = "x"\nlearner = "bc"\nplant = "bicycle"\n\n[train]\nepochs = 4\n')
    assert not _same_config(old, config)
    old.write_text("not toml [")
    assert not _same_config(old, config)


def test_a_run_data_set_recorded_before_a_defaulted_key_or_under_another_name_resumes(tmp_path):

    from ampc.run.config import parse_config
    from ampc.run.experiment import _run_data_config

    config = parse_config({"name": "new-name", "learner": "dagger", "plant": "bicycle"})
    old = config.to_dict()
    old["name"] = "old-name"
    del old["falsify"]  # as written before the [falsify] section existed
    from ampc.data import Dataset
    from ampc.plants import load_plant

    Dataset.create(tmp_path, load_plant("bicycle"), config={"job": "dagger", "config": old}).close()
    assert _run_data_config(tmp_path, "dagger", config) == {"job": "dagger", "config": old}
    other = config.with_updates(seed=5)
    assert _run_data_config(tmp_path, "dagger", other) == {"job": "dagger", "config": other.to_dict()}
    assert _run_data_config(tmp_path, "falsify", config)["job"] == "falsify"


def test_set_overrides_and_config_show(tmp_path):
    from ampc.run.config import apply_overrides, default_toml

    cfg = apply_overrides(ExperimentConfig(learner="dagger"), ["dagger.iterations=3", "mpc.solver=ipopt",
                                                               "policy.hidden=[32, 32]", "seed=4"])
    assert (cfg.dagger.iterations, cfg.mpc.solver, cfg.policy.hidden, cfg.seed) == (3, "ipopt", (32, 32), 4)
    with pytest.raises(AmpcError, match="dagger.iteratons"):
        apply_overrides(cfg, ["dagger.iteratons=3"])
    with pytest.raises(AmpcError, match="section.key=value"):
        apply_overrides(cfg, ["dagger.iterations"])
    shown = __import__("tomllib").loads(default_toml("dagger"))
    assert shown["dagger"]["iterations"] == 10 and "falsify" not in shown and shown["ocp"]["horizon"] == 20
    proc = subprocess.run([sys.executable, "-m", "ampc", "config", "show", "--learner", "falsify"],
                          capture_output=True, text=True)
    assert proc.returncode == 0 and "[falsify]" in proc.stdout and "[dagger]" not in proc.stdout


def test_set_corrects_a_bad_value_of_the_file_before_it_is_validated(tmp_path):
    """A config file with a bad value is usable when --set gives a good one (the file alone is refused)."""
    from ampc.run.config import load_config

    path = tmp_path / "bad.toml"
    path.write_text('learner = "dagger"\n[dagger]\niterations = -3\n[train]\nepochs = 2\n')
    with pytest.raises(AmpcError, match="bad.toml"):
        load_config(path)
    cfg = load_config(path, ["dagger.iterations=2"])
    assert cfg.dagger.iterations == 2 and cfg.train.epochs == 2
    with pytest.raises(AmpcError, match="with --set"):
        load_config(path, ["dagger.iterations=-1"])


def test_config_show_explains_every_key_and_which_table_decides(tmp_path):
    """`ampc config show` is valid TOML equal to the config, with every key's meaning from its
    dataclass's docs on its line, and says which [data] keys a learner does not read."""
    import tomllib

    rc, out, err = run_ampc("config", "show", "--learner", "dagger", cwd=tmp_path)
    assert rc == 0, err
    shown = tomllib.loads(out)
    cfg = ExperimentConfig(learner="dagger")
    assert {k: v for k, v in shown.items() if k != "parameters"} == {
        k: v for k, v in cfg.to_dict().items() if k in shown and k != "parameters"}
    lines = [line for line in out.splitlines() if "=" in line and not line.startswith("#")]
    assert all("  # " in line for line in lines), [line for line in lines if "  # " not in line]
    assert "episodes_per_iteration = 40  # rollouts of the current policy per iteration" in out
    assert "episodes = 1600  # " in out and "(not read by dagger: [dagger] decides)" in out
    assert "validation_fraction = 0.2  # share of *episodes* held out for validation (the last ones)\n" in out
    # keys that are unset (no TOML value) are listed too, as comments: every key of every table
    assert "# q = (unset)  # diagonal of the state weight Q" in out and "# jit = (unset)  # " in out
    from dataclasses import fields

    from ampc.ocp.config import OCPConfig
    from ampc.teacher import MPCConfig

    for table, cls in (("ocp", OCPConfig), ("mpc", MPCConfig)):
        for f in fields(cls):
            assert f"\n{f.name} = " in out or f"\n# {f.name} = (unset)" in out, (table, f.name)


def test_the_ocp_table_holds_what_is_optimised_and_older_mpc_keys_are_read_into_it():
    cfg = parse_config({"ocp": {"horizon": 12, "slack_linear": 5.0}, "mpc": {"solver": "ipopt"}})
    assert cfg.ocp.horizon == 12 and cfg.ocp.slack_linear == 5.0 and cfg.mpc.solver == "ipopt"
    assert "[ocp]" in cfg.to_toml() and "horizon" not in cfg.to_dict()["mpc"]
    older = parse_config({"mpc": {"horizon": 12, "slack_linear": 5.0, "solver": "ipopt"}})  # a config of before [ocp]
    assert older == cfg
    assert parse_config({"mpc": {"horizon": 12}, "ocp": {"horizon": 12}}).ocp.horizon == 12
    with pytest.raises(AmpcError, match=r"mpc.horizon = 12 and ocp.horizon = 30.*remove it from \[mpc\]"):
        parse_config({"mpc": {"horizon": 12}, "ocp": {"horizon": 30}})
    assert apply_overrides(cfg, ["ocp.horizon=7"]).ocp.horizon == 7


def test_training_on_a_data_set_takes_the_ocp_and_solver_it_was_collected_with():
    """`ampc train --data` evaluates with the teacher the data set's manifest records: its [ocp]
    (the horizon) as well as its [mpc], also from a data set of before [ocp] (all in mpc)."""
    from types import SimpleNamespace

    from ampc.run.experiment import _config_for_dataset

    now = {"job": "collect", "plant": "bicycle", "ocp": {"horizon": 6, "q": None, "state_bounds": "soft"},
           "mpc": {"solver": "ipopt", "jit": None}}
    before = {"job": "collect", "plant": "bicycle", "mpc": {"horizon": 6, "q": None, "slack_linear": 100.0,
                                                            "solver": "ipopt", "jit": None}}
    for recorded in (now, before):
        cfg = _config_for_dataset(ExperimentConfig(), SimpleNamespace(manifest={"config": recorded}), "ds")
        assert cfg.ocp.horizon == 6 and cfg.mpc.solver == "ipopt", recorded
    given = ExperimentConfig().with_updates(ocp={"horizon": 9})  # the user's own choice wins
    assert _config_for_dataset(given, SimpleNamespace(manifest={"config": now}), "ds").ocp.horizon == 9
