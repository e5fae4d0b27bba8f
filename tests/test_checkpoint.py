"""Model checkpoints and training states: safetensors + JSON, no pickles, clear errors."""

import dataclasses

import numpy as np
import pytest
import torch

from tailorme.learn import checkpoint as C
from tailorme.learn import hierarchy as H
from tailorme.errors import TailorMeError
from tailorme.learn.network import TailorMeNet


@pytest.fixture(scope="module")
def net(template):
    torch.manual_seed(3)
    model = TailorMeNet(H.hierarchy(template))
    rng = np.random.default_rng(0)
    n = model.n_vertices
    model.set_statistics(template_mean(template) + rng.normal(0, 1e-3, (n, 3)),
                         rng.uniform(0.005, 0.02, (n, 3)), rng.normal(1, 0.1, 7),
                         rng.uniform(0.01, 0.05, 7))
    with torch.no_grad():
        for p in model.parameters():
            p.add_(torch.randn_like(p) * 1e-3)
    return model


def template_mean(template):
    return np.concatenate([template.mean_wrap, template.mean_skin])


@pytest.fixture(scope="module")
def saved(net, template, tmp_path_factory):
    path = tmp_path_factory.mktemp("ckpt") / "model.safetensors"
    prov = C.provenance(["tailorme", "train", "--epochs", "3"], seed=7, epochs=3,
                        hyperparameters={"lr": 1e-4}, population={"source": "pop"})
    C.save_checkpoint(path, net, template, sex="male", provenance=prov, extra={"val": 1.5})
    return path


def test_round_trip_bitwise(net, saved, template):
    ck = C.load_checkpoint(saved, template)
    a, b = net.state_dict(), ck.model.state_dict()
    assert a.keys() == b.keys()
    assert {"x_mean", "x_std", "m_mean", "m_std"} <= set(b)
    for k in a:
        assert a[k].dtype == b[k].dtype and torch.equal(a[k], b[k]), k
    assert not ck.model.training
    m = ck.meta
    assert ck.sex == "male" and m["template_hash"] == template.hash
    assert m["hierarchy_key"] == net.hierarchy_key
    assert tuple(m["measurements"]) == net.config.measurements == ck.measurements
    np.testing.assert_allclose(m["measurement_std"], net.m_std.numpy())
    assert ck.provenance["command"] == ["tailorme", "train", "--epochs", "3"]
    assert ck.provenance["seed"] == 7 and ck.provenance["population"] == {"source": "pop"}
    assert ck.provenance["date"] and "git_commit" in ck.provenance
    assert m["extra"] == {"val": 1.5}
    assert C.read_meta(saved)["sha256"] == m["sha256"]
    # the same forward pass
    x = torch.as_tensor(template_mean(template), dtype=torch.float32)[None]
    with torch.no_grad():
        net.eval()
        torch.testing.assert_close(ck.model(x, torch.ones(1, 7))[0], net(x, torch.ones(1, 7))[0],
                                   rtol=0, atol=0)


def _one_line_error(path, template, match):
    with pytest.raises(TailorMeError, match=match) as exc:
        C.load_checkpoint(path, template)
    assert "\n" not in str(exc.value) and str(path) in str(exc.value)


def test_corrupt_files(saved, template, tmp_path):
    data = saved.read_bytes()
    cases = {"empty": b"", "garbage": b"hello world, not a checkpoint" * 10,
             "truncated": data[: len(data) // 2], "header_only": data[:200]}
    for name, content in cases.items():
        p = tmp_path / f"{name}.safetensors"
        p.write_bytes(content)
        _one_line_error(p, template, "checkpoint")
    flipped = bytearray(data)
    flipped[-1000] ^= 0xFF  # a bit flip in the tensor data
    p = tmp_path / "flipped.safetensors"
    p.write_bytes(bytes(flipped))
    _one_line_error(p, template, "checksum")
    _one_line_error(tmp_path / "missing.safetensors", template, "cannot read")


def test_wrong_template(saved, template):
    other = dataclasses.replace(template, hash="f" * 64)
    _one_line_error(saved, other, "template")


def test_state_is_not_a_model(net, template, tmp_path):
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    p = C.save_state(tmp_path / "state.safetensors", net, opt, template, {"step": 0})
    _one_line_error(p, template, "expected")


def test_optimizer_flatten_round_trip():
    torch.manual_seed(0)
    lin = torch.nn.Linear(4, 3)
    opt = torch.optim.Adam(lin.parameters(), lr=1e-2, betas=(0.8, 0.9))
    for _ in range(2):
        opt.zero_grad()
        lin(torch.randn(5, 4)).pow(2).sum().backward()
        opt.step()
    tensors, doc = C.flatten_optimizer(opt.state_dict())
    assert all(k.startswith("optim.") for k in tensors)
    import json

    back = C.unflatten_optimizer(tensors, json.loads(json.dumps(doc)))
    ref = opt.state_dict()
    assert back["state"].keys() == ref["state"].keys()
    for pid in ref["state"]:
        for k, v in ref["state"][pid].items():
            assert torch.equal(back["state"][pid][k], v)
    opt2 = torch.optim.Adam(lin.parameters(), lr=5.0)
    opt2.load_state_dict(back)
    assert opt2.param_groups[0]["lr"] == 1e-2 and tuple(opt2.param_groups[0]["betas"]) == (0.8, 0.9)


def test_state_round_trip(net, template, tmp_path):
    import random

    opt = torch.optim.Adam(net.parameters(), lr=1e-4)
    for p in net.parameters():
        p.grad = torch.full_like(p, 1e-3)
    opt.step()
    torch.manual_seed(11)
    np.random.seed(12)
    random.seed(13)
    path = C.save_state(tmp_path / "state.safetensors", net, opt, template,
                        {"epoch": 2, "batch": 5, "step": 17}, {"sex": "male", "run": {"lr": 1e-4}})
    expect = (torch.rand(3), np.random.rand(3), random.random())
    torch.manual_seed(0)
    fresh = TailorMeNet(H.hierarchy(template))
    opt2 = torch.optim.Adam(fresh.parameters(), lr=1.0)
    doc = C.load_state(path, fresh, opt2, template)
    assert doc["counters"] == {"epoch": 2, "batch": 5, "step": 17}
    assert doc["train"]["run"] == {"lr": 1e-4}
    for a, b in zip(net.state_dict().values(), fresh.state_dict().values()):
        assert torch.equal(a, b)
    s1, s2 = opt.state_dict(), opt2.state_dict()
    assert s2["param_groups"][0]["lr"] == 1e-4
    for pid in s1["state"]:
        for k in s1["state"][pid]:
            assert torch.equal(s1["state"][pid][k], s2["state"][pid][k])
    got = (torch.rand(3), np.random.rand(3), random.random())
    assert torch.equal(got[0], expect[0]) and np.array_equal(got[1], expect[1])
    assert got[2] == expect[2]


def test_hyperparameter_search_one_trial(mean, template, tmp_path):
    """tailorme.learn.train.search (Optuna, SQLite storage): one 1-step trial, recorded and loadable."""
    optuna = pytest.importorskip("optuna")
    from tailorme.population.subjects import Population, Subject
    from tailorme.learn.train import TrainConfig, search

    subs = tuple(Subject(f"s{i}", "male", mean.scaled([1 + 0.01 * i, 1 - 0.01 * i, 1]), {}, sp)
                 for i, sp in enumerate(["train", "train", "train", "val"]))
    pop = Population("male", subs)
    base = TrainConfig(sex="male", epochs=1, steps_per_epoch=1, quads_per_batch=1)
    res = search(pop, template, tmp_path, n_trials=1, base=base, seed=1)
    assert res["n_trials"] == 1 and np.isfinite(res["best_val_mae_mm"])
    assert set(res["best_params"]) == {"lr", "beta", "lam"}
    assert (tmp_path / "search.db").is_file()
    ck = C.load_checkpoint(f"{res['best_out_dir']}/best.safetensors", template)
    assert ck.provenance["hyperparameters"]["lr"] == pytest.approx(res["best_params"]["lr"])
    study = optuna.load_study(study_name="tailorme-male", storage=res["storage"])
    assert len(study.trials) == 1


def test_dataloader_worker_batches_match(mean, template):
    """(Data, kept here for the time budget of test_train.py.) A DataLoader worker builds its
    own transfer and yields exactly the batches of the main process."""
    from torch.utils.data import DataLoader

    from tailorme.learn.data import make_dataset
    from tailorme.population.subjects import Population, Subject

    subs = tuple(Subject(f"s{i}", "female", mean.scaled([1 + 0.01 * i, 1 - 0.01 * i, 1]), {},
                         "train") for i in range(3))
    ds = make_dataset(Population("female", subs), template, quads_per_batch=1,
                      steps_per_epoch=3, seed=2)
    ds.set_epoch(4)
    got = list(DataLoader(ds, batch_size=None, sampler=range(1, 3), num_workers=1))
    assert [b["step"] for b in got] == [1, 2] and all(b["epoch"] == 4 for b in got)
    for b in got:
        ref = ds[b["step"]]
        assert torch.equal(b["x"], ref["x"]) and torch.equal(b["m"], ref["m"])
        assert torch.equal(b["quads"], ref["quads"])


def _edit_meta(data: bytes, edit) -> bytes:
    """The safetensors bytes with the tailorme JSON changed by ``edit(doc)``, checksums kept."""
    import json
    import struct

    n = struct.unpack("<Q", data[:8])[0]
    header = json.loads(data[8:8 + n])
    doc = json.loads(header["__metadata__"]["tailorme"])
    edit(doc)
    header["__metadata__"]["tailorme"] = json.dumps(doc, sort_keys=True)
    raw = json.dumps(header).encode()
    raw += b" " * (-len(raw) % 8)
    return struct.pack("<Q", len(raw)) + raw + data[8 + n:]


def test_edited_metadata_is_caught(saved, template, tmp_path):
    """Sex, measurement statistics, the population recipe: a changed value without a new
    checksum gives one line "checkpoint ... has been modified", from both readers."""
    data = saved.read_bytes()
    same = tmp_path / "same.safetensors"
    same.write_bytes(_edit_meta(data, lambda d: None))  # rewritten header, nothing changed
    assert C.load_checkpoint(same, template).sex == "male"

    def sex(d):
        d["sex"] = "female"

    def stats(d):
        d["measurement_std"][2] *= 1.01

    def recipe(d):
        d["provenance"]["population"] = {"recipe": {"recipe": "anny-population/1", "seed": 1}}

    def checksum_dropped(d):
        del d["meta_sha256"]

    for edit in (sex, stats, recipe, checksum_dropped):
        p = tmp_path / f"{edit.__name__}.safetensors"
        p.write_bytes(_edit_meta(data, edit))
        _one_line_error(p, template, "has been modified")
        with pytest.raises(TailorMeError, match=f"checkpoint {p} has been modified"):
            C.read_meta(p)


def test_shipped_models_carry_a_recipe_and_no_machine_paths(template):
    """The shipped weights and their evaluation files name no path of the machine that made
    them; the weights record their training population by its recipe and split hashes."""
    import json
    import re
    from pathlib import Path

    import tailorme
    from tailorme.population.anny import RECIPE
    from tailorme.population.subjects import MIX_RECIPE

    folder = Path(tailorme.__file__).parent / "weights"
    files = sorted(folder.iterdir())
    assert {p.name for p in files} >= {"female.safetensors", "male.safetensors",
                                       "female-eval.json", "male-eval.json"}
    for p in files:
        assert not re.search(rb"/tmp|/home|/root|/work|/Users", p.read_bytes()), p.name
    for sex in ("female", "male"):
        ck = C.load_checkpoint(folder / f"{sex}.safetensors", template)
        pop = ck.provenance["population"]
        # the open population, alone or (fine-tuned) beside recipe real-v2-standing
        mix = pop["recipe"]["recipe"] == MIX_RECIPE
        parts = pop["recipe"]["parts"] if mix else [pop["recipe"]]
        assert [p.get("sampling", "open-v1") for p in parts] in (
            ["open-v1"], ["open-v1", "real-v2-standing"])
        for part in parts:
            assert part["recipe"] == RECIPE and part["sex"] == sex
            assert part["n"] == 200 and part["seed"] == 0
            assert part["template_hash"] == template.hash
        assert pop["hashes"]["train"] == ck.provenance["population_hash"]
        k = len(parts)
        assert pop["counts"] == {"train": 117 * k, "val": 41 * k, "test": 42 * k}
        ev = json.loads((folder / f"{sex}-eval.json").read_text())
        assert ev["population"]["hash"] == pop["hashes"]["test"] and ev["n_samples"] == 42 * k
        assert ck.meta["extra"]["evaluation"]["mae_mm"] == ev["mae_mm"]
