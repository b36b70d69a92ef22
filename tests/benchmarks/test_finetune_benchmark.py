"""``benchmarks/finetune.py --from-scratch`` at a tiny size: a fresh network of the run's
architecture, trained with no labels, saved and judged; and the fresh network itself."""

import json

import numpy as np
import torch

from tests.inprocess import run_ampc
from tests.learners.test_finetune_cli import SMALL


def test_fresh_policy_keeps_the_spec_and_redraws_the_weights(tmp_path):
    from ampc.plants import load_plant
    from ampc.policy import Policy
    from benchmarks.finetune import fresh_policy

    trained = Policy.from_plant(load_plant("bicycle"), hidden=(8, 8), seed=3)
    with torch.no_grad():
        for w in trained.parameters():
            w.add_(1.0)  # as training would: nothing of these weights may survive
    a, b, c = fresh_policy(trained, 0), fresh_policy(trained, 0), fresh_policy(trained, 1)
    assert a.spec == trained.spec
    for name, buf in trained.named_buffers():  # the normalisation boxes
        assert torch.equal(dict(a.named_buffers())[name], buf), name
    flat = lambda p: torch.cat([w.detach().flatten() for w in p.parameters()])  # noqa: E731
    assert torch.equal(flat(a), flat(b)) and not torch.equal(flat(a), flat(c))
    assert not torch.isclose(flat(a), flat(trained)).any()


def test_from_scratch_trains_without_labels(tmp_path):
    from benchmarks import finetune as bench

    (tmp_path / "c.toml").write_text(SMALL)
    rc, out, err = run_ampc("train", "--config", "c.toml", "--out", "bc", "--workers", "1", "--quiet", cwd=tmp_path)
    assert rc == 0, err
    bench.main(["--quick", "--run", str(tmp_path / "bc"), "--from-scratch", "--save", str(tmp_path / "saved"),
                "--imitation-weight", "1,100", "--results-dir", str(tmp_path / "results")])
    saved = json.loads((tmp_path / "results" / "finetune-quick.json").read_text())
    assert list(saved["rows"]) == ["from scratch (no labels)"]  # neither the run's policy nor one per weight
    log = saved["finetune"]["from scratch (no labels)"]
    assert all(s["starts"]["dataset"] == 0 for s in log["stages"])
    assert all(row["imitation"] == 0.0 for row in log["history"])
    assert np.isfinite([row["objective"] for row in log["history"]]).all()
    scratch = tmp_path / "saved" / "scratch" / "policy.safetensors"
    assert scratch.is_file() and scratch.read_bytes() != (tmp_path / "bc" / "policy" / "policy.safetensors").read_bytes()
