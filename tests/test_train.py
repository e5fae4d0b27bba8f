"""Quadruplet data, training (resume after a kill, 2-process DDP) and evaluation.

A tiny synthetic population (smooth warps of the mean): 4 train, 1 val, 2 test subjects.
Batches hold Q = 2 quadruplets (8 samples); a step costs ~2-3 s on 2 CPU cores.
"""

import csv
import json
import os
import pickle
import socket
import subprocess
import sys

import numpy as np
import pytest
import torch

from tailorme.learn import checkpoint as C
from tailorme.learn.data import (epoch_quadruplets, make_dataset, quadruplet_pairs)
from tailorme.population.subjects import Population, Subject
from tailorme.core.template import N_WRAP
from tailorme.learn.train import TrainConfig, train

SPLITS = ["train"] * 4 + ["val", "test", "test"]


def warp(p, seed, amp=0.01):
    rng = np.random.default_rng(seed)
    out = p.copy()
    for ax in range(3):
        k = rng.normal(size=3) * 2.0
        out[:, ax] += amp * np.sin(p @ k + rng.uniform(0, 2 * np.pi))
    return out


@pytest.fixture(scope="module")
def pop(mean):
    subs = tuple(Subject(f"s{i}", "female",
                         mean.map(lambda p, i=i: warp(p, i)).scaled([1 + 0.01 * i, 1 - 0.01 * i, 1]),
                         {}, sp) for i, sp in enumerate(SPLITS))
    return Population("female", subs)


def test_epoch_quadruplets():
    q = epoch_quadruplets(5, 200, seed=1, epoch=2, rank=0)
    assert q.shape == (200, 4) and q.min() >= 0 and q.max() < 5
    assert (q[:, 0] != q[:, 1]).all() and (q[:, 2] != q[:, 3]).all()
    assert np.array_equal(q, epoch_quadruplets(5, 200, 1, 2, 0))
    assert not np.array_equal(q, epoch_quadruplets(5, 200, 1, 2, 1))  # per rank
    assert not np.array_equal(q, epoch_quadruplets(5, 200, 1, 3, 0))  # per epoch
    skel, tissue = quadruplet_pairs(np.array([[0, 1, 2, 3]]))
    assert skel.tolist() == [0, 0, 1, 1] and tissue.tolist() == [2, 3, 2, 3]


def test_quadruplet_batch_structure(pop, template, tmp_path):
    ds = make_dataset(pop, template, quads_per_batch=2, steps_per_epoch=2, seed=5,
                      cache_dir=tmp_path)
    b = ds[1]
    x, m, quads = b["x"], b["m"], b["quads"].numpy()
    assert x.shape == (8, N_WRAP + 23752, 3) and x.dtype == torch.float32 and m.shape == (8, 7)
    assert np.array_equal(quads, ds.quads[2:4])
    train_x = ds.gen.samples
    for q in range(2):
        k, l, mm, n = quads[q]
        rows = x[4 * q: 4 * q + 4]
        # km, kn share skeleton k; lm, ln share skeleton l: identical wraps and lengths
        assert torch.equal(rows[0, :N_WRAP], rows[1, :N_WRAP])
        assert torch.equal(rows[2, :N_WRAP], rows[3, :N_WRAP])
        np.testing.assert_array_equal(rows[0, :N_WRAP].numpy(), train_x[k, :N_WRAP].astype(np.float32))
        np.testing.assert_array_equal(rows[2, :N_WRAP].numpy(), train_x[l, :N_WRAP].astype(np.float32))
        mq = m[4 * q: 4 * q + 4]
        torch.testing.assert_close(mq[0, :3], mq[1, :3])
        torch.testing.assert_close(mq[2, :3], mq[3, :3])
        # different tissues on one skeleton give different skins
        assert (rows[0, N_WRAP:] - rows[1, N_WRAP:]).abs().max() > 1e-4
        assert torch.isfinite(rows).all()
    # X_aa is the subject itself
    xs, ms = ds.gen.generate(np.array([2]), np.array([2]))
    np.testing.assert_array_equal(xs[0], train_x[2].astype(np.float32))
    # the on-disk cache gives the same batch; the dataset pickles (for DataLoader workers)
    assert len(list(ds.gen.cache_dir.glob("*.npz"))) > 0 and ds.gen.cache_dir.parent == tmp_path
    ds2 = pickle.loads(pickle.dumps(ds))
    assert ds2.gen._vt is None
    b2 = ds2[1]
    assert torch.equal(b2["x"], x) and torch.equal(b2["m"], m)
    ds.set_epoch(1)
    assert not np.array_equal(ds.quads, ds2.quads)


def _params(path, template):
    return C.load_checkpoint(path, template).model.state_dict()


def test_train_resume_after_kill_and_evaluate(pop, template, tmp_path):
    """4 steps uninterrupted == 2 steps, "kill", resume 2 steps (across an epoch end with
    validation and model checkpoint; 3 batches per epoch). 4 + 2 + 2 steps, not 6 + 3 + 3:
    a step costs ~3 s here and the file must stay under 90 s."""
    cfg = TrainConfig(sex="female", epochs=2, quads_per_batch=2, steps_per_epoch=3, seed=3,
                      checkpoint_every=1, max_steps=4, quiet=True)
    full = train(cfg, pop, template, tmp_path / "full")
    assert not full["finished"] and full["step"] == 4
    # "kill" after step 2 (mid epoch 0), then resume the same run (up to step 4)
    part = train(dataclasses_replace(cfg, max_steps=2), pop, template, tmp_path / "resumed")
    assert not part["finished"] and part["step"] == 2
    assert C.read_meta(tmp_path / "resumed" / "state.safetensors")["counters"]["batch"] == 2
    # a row logged after the last state was saved, before the kill, is dropped on resume
    with open(tmp_path / "resumed" / "metrics.csv", "a") as fh:
        fh.write("train,3,0,2,999,,,,,,,,1,,,,1\n")
    res = train(cfg, pop, template, tmp_path / "resumed")
    assert res["step"] == 4
    states = [C.read_tensors(tmp_path / run / "state.safetensors", C.STATE_FORMAT)
              for run in ("full", "resumed")]
    assert states[0][1]["counters"] == states[1][1]["counters"]
    assert states[0][1]["counters"]["epoch"] == 1 and states[0][1]["counters"]["batch"] == 1
    ta, tb = states[0][0], states[1][0]
    assert ta.keys() == tb.keys() and any(k.startswith("optim.") for k in ta)
    for k in ta:
        if not k.startswith("rng."):
            torch.testing.assert_close(ta[k], tb[k], rtol=1e-5, atol=1e-6, msg=k)
    a = _params(tmp_path / "full" / "model.safetensors", template)  # written at epoch 0 end
    b = _params(tmp_path / "resumed" / "model.safetensors", template)
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=1e-5, atol=1e-6)
    rows = {}
    for run in ("full", "resumed"):
        with open(tmp_path / run / "metrics.csv") as fh:
            rows[run] = list(csv.DictReader(fh))
    assert [r["kind"] for r in rows["full"]] == ["train", "train", "train", "val", "train"]
    assert [(r["kind"], r["step"]) for r in rows["full"]] == \
        [(r["kind"], r["step"]) for r in rows["resumed"]]
    losses = [float(r["loss"]) for r in rows["full"] if r["kind"] == "train"]
    assert all(np.isfinite(losses))
    np.testing.assert_allclose(losses, [float(r["loss"]) for r in rows["resumed"]
                                        if r["kind"] == "train"], rtol=1e-4)
    assert all(float(r["samples_per_s"]) > 0 for r in rows["full"] if r["kind"] == "train")
    # a different setting refuses to resume
    with pytest.raises(Exception, match="other settings"):
        train(dataclasses_replace(cfg, lr=1e-3), pop, template, tmp_path / "resumed")
    ck = C.load_checkpoint(tmp_path / "full" / "model.safetensors", template)
    assert ck.provenance["hyperparameters"]["lr"] == 1.71e-4 and ck.provenance["seed"] == 3
    assert ck.meta["extra"]["val_mae_mm"] > 0

    from tailorme.learn.evaluate import evaluate

    out = evaluate(ck, pop, "test", json_path=tmp_path / "eval.json",
                   png_path=tmp_path / "eval.png", template=template, n_quads=2)
    keys = ["sex", "split", "n_samples", "wrap_mae_mm", "skin_mae_mm", "max_vertex_error_mm",
            "bt_diag_mean", "bt_offdiag_rms", "decoupling_wrap_mm", "decoupling_skin_mm",
            "swap_wrap_mae_mm", "swap_skin_mae_mm", "swap_recon_wrap_mae_mm"]
    assert all(k in out for k in keys)
    assert out["sex"] == "female" and out["split"] == "test" and out["n_samples"] == 2
    for k in keys[3:]:
        assert np.isfinite(out[k]), k
    assert 0 < out["wrap_mae_mm"] < 100 and out["max_vertex_error_mm"] >= out["skin_mae_mm"]
    assert out["n_swaps"] == 8 and out["swap_wrap_mae_mm"] > 0  # 2 quadruplets
    assert len(out["tissue_latent_wrap_to_skin"]["per_latent"]) == 48  # every z_soft entry
    # the checkpoint names its population by split hashes (no recipe: a population of its own)
    trained = ck.provenance["population"]
    assert trained["recipe"] is None and trained["counts"] == {"train": 4, "val": 1, "test": 2}
    assert out["population"]["hash_matches"] is True
    assert out["checkpoint"] == {"file": "model.safetensors", "sha256": ck.meta["sha256"]}
    assert json.loads((tmp_path / "eval.json").read_text())["n_samples"] == 2
    assert (tmp_path / "eval.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_latent_swap_and_tissue_response_equal_a_direct_computation(pop, template):
    """The evaluation's decoupling numbers against the same computation written out by hand,
    with the shipped network on a tiny product (one quadruplet of warped means)."""
    import torch

    from tailorme.core.template import N_WRAP
    from tailorme.learn.data import SampleGenerator, population_hash, subject_arrays
    from tailorme.learn.evaluate import latent_swap, tissue_latent_response
    from tailorme.shape.model import TailorMe

    net = TailorMe.load("female", template).net
    subs = pop.split("train")[:3]
    x, m = subject_arrays(subs, template)
    gen = SampleGenerator(x, m, template, population_hash(subs, template))
    xs, ms = gen.generate(*quadruplet_pairs(np.array([[0, 1, 2, 0]])))  # k, l, m, n
    X, M = torch.from_numpy(xs), torch.from_numpy(ms.astype(np.float32))
    out = latent_swap(net, X, M)
    codes = [net.code(X[i:i + 1], M[i:i + 1])[0] for i in range(4)]  # km, kn, lm, ln
    soft = torch.from_numpy(net.layout.part("soft"))
    wrap, skin, rwrap = [], [], []
    for target, skel_of, tissue_of in ((0, 1, 2), (1, 0, 3), (2, 3, 0), (3, 2, 1)):
        c = codes[skel_of].clone()
        c[soft] = codes[tissue_of][soft]
        d = (net.decode(c[None])[0] - X[target]).double().abs() * 1000.0
        wrap.append(float(d[:N_WRAP].mean()))
        skin.append(float(d[N_WRAP:].mean()))
        r = (net.decode(codes[target][None])[0] - X[target]).double().abs() * 1000.0
        rwrap.append(float(r[:N_WRAP].mean()))
    assert out["n"] == 4
    assert out["wrap"] == pytest.approx(np.mean(wrap), rel=1e-4)
    assert out["skin"] == pytest.approx(np.mean(skin), rel=1e-4)
    assert out["recon_wrap"] == pytest.approx(np.mean(rwrap), rel=1e-4)
    # a quadruplet of one sample: every swap is that sample's own code, so swap == recon
    same = latent_swap(net, X[[1, 1, 1, 1]], M[[1, 1, 1, 1]])
    assert same["wrap"] == pytest.approx(same["recon_wrap"], rel=1e-6)
    assert same["skin"] == pytest.approx(same["recon_skin"], rel=1e-6)
    with pytest.raises(ValueError, match="whole quadruplets"):
        latent_swap(net, X[:3], M[:3])

    s = net.layout.slices["z_soft"]
    j = s.start + 5
    resp = tissue_latent_response(net, X, M, template, latents=[j, s.start])
    assert len(resp["ratio"]["per_latent"]) == 2
    code = net.code(X, M)
    sd = code.std(0, unbiased=True)
    outside = np.flatnonzero(~template.excluded_mask)
    dw = ds = 0.0
    for sign in (1.0, -1.0):
        c2 = code.clone()
        c2[:, j] += sign * 2.0 * sd[j]
        d = (net.decode(c2) - net.decode(code)).double().norm(dim=2).numpy() * 1000.0
        dw += d[:, :N_WRAP].mean() / 2
        ds += d[:, N_WRAP:][:, outside].mean() / 2
    assert resp["ratio"]["per_latent"][0] == pytest.approx(dw / ds, rel=1e-4)
    assert resp["ratio"]["worst"] >= resp["ratio"]["median"] >= 0.0


def test_smoothness_loss_weighs_noise_not_offsets(template, mean):
    from tailorme.learn.train import layers_laplacian, smoothness_loss

    lap = layers_laplacian(template)
    x = torch.from_numpy(mean.sample()[None].astype(np.float32))
    one = torch.tensor(1.0)
    shifted = x + torch.tensor([0.01, -0.02, 0.005])    # a 2 cm offset: no roughness
    assert float(smoothness_loss(shifted, x, lap, one)) < 1e-7
    noisy = x + 0.001 * torch.randn(x.shape, generator=torch.Generator().manual_seed(0))
    val = float(smoothness_loss(noisy, x, lap, one))     # 1 mm noise: ~0.9 mm per coordinate
    assert 5e-4 < val < 1.5e-3
    assert float(smoothness_loss(noisy, x, lap, torch.tensor(0.01))) == pytest.approx(val / 0.01)


def test_train_warm_start_from_a_checkpoint(pop, template, tmp_path):
    """--init: the run starts from a checkpoint's weights and statistics (fine-tuning), is
    named by the checkpoint's checksum, and refuses another sex."""
    base = TrainConfig(sex="female", epochs=1, quads_per_batch=2, steps_per_epoch=1, seed=3,
                       quiet=True)
    train(base, pop, template, tmp_path / "base")
    init = C.load_checkpoint(tmp_path / "base" / "model.safetensors", template)
    other = Population("female", tuple(Subject(s.id, s.sex, s.layers.scaled(1.05), {}, s.split)
                                       for s in pop))
    cfg = dataclasses_replace(base, seed=4, max_steps=1, smooth=0.5,
                              init=str(tmp_path / "base" / "model.safetensors"))
    train(cfg, other, template, tmp_path / "warm")
    with open(tmp_path / "warm" / "metrics.csv") as fh:
        assert float(next(csv.DictReader(fh))["smooth"]) > 0   # L_S logged
    tensors, doc = C.read_tensors(tmp_path / "warm" / "state.safetensors", C.STATE_FORMAT)
    assert doc["train"]["run"]["init"] == init.meta["sha256"]
    start = init.model.state_dict()
    for k in ("x_mean", "x_std", "m_mean", "m_std"):   # the checkpoint's, not ``other``'s
        assert torch.equal(tensors[f"model.{k}"], start[k]), k
    # one Adam step moves every weight by at most ~lr from the checkpoint's
    moved = max(float((tensors[f"model.{k}"] - v).abs().max()) for k, v in start.items())
    assert 0 < moved <= 1.71e-4 * 1.05
    with pytest.raises(Exception, match="other settings"):   # another start, same folder
        train(dataclasses_replace(cfg, init=None), other, template, tmp_path / "warm")
    with pytest.raises(Exception, match="a female model"):
        train(dataclasses_replace(cfg, sex="male"),
              Population("male", tuple(Subject(s.id, "male", s.layers, {}, s.split)
                                       for s in pop)), template, tmp_path / "male")


def dataclasses_replace(cfg, **kw):
    import dataclasses

    return dataclasses.replace(cfg, **kw)


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_ddp_two_processes(pop, template, tmp_path):
    """torchrun running the CLI's train, 2 CPU processes (gloo), Q = 1 quadruplet per rank
    (8 samples per step), 2 steps."""
    pop.save(tmp_path / "pop", template)
    out = tmp_path / "ddp"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nnodes=1", "--nproc_per_node=2",
           "--master-addr=127.0.0.1", f"--master-port={_free_port()}", "-m", "tailorme.app.cli",
           "train", "--population", str(tmp_path / "pop"), "--sex", "female", "--epochs", "1",
           "--steps-per-epoch", "2", "--quads", "1", "--out", str(out), "--quiet"]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=240, env=env)
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads((out / "result.json").read_text())
    assert res["world_size"] == 2 and res["step"] == 2 and res["finished"]
    assert res["ddp_max_param_diff"] == 0.0  # identical parameters on both ranks
    ck = C.load_checkpoint(out / "model.safetensors", template)
    assert ck.provenance["world_size"] == 2
    assert ck.provenance["command"][:2] == ["tailorme", "train"]
    assert ck.provenance["command"][-1] == "--quiet" and "--population" in ck.provenance["command"]
    assert ck.provenance["population"]["source"] == "pop"


@pytest.mark.slow
def test_train_cli_killed_by_sigkill_resumes_to_the_same_weights(pop, template, tmp_path):
    """``tailorme train`` killed by SIGKILL at random moments (after its first training
    state), rerun with the same arguments until it finishes: the final weights equal an
    uninterrupted run's (float noise at most). 6 steps over 2 epochs, a state every step."""
    import time

    pop.save(tmp_path / "pop", template)
    env = dict(os.environ, OMP_NUM_THREADS="1")

    def start(out):
        cmd = [sys.executable, "-m", "tailorme.app.cli", "train", "--population",
               str(tmp_path / "pop"), "--sex", "female", "--epochs", "2",
               "--steps-per-epoch", "3", "--quads", "1", "--checkpoint-every", "1",
               "--seed", "2", "--out", str(out), "--quiet"]
        return subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)

    full = start(tmp_path / "full")
    assert full.wait(timeout=600) == 0, full.stderr.read()[-3000:]
    rng = np.random.default_rng(9)
    out = tmp_path / "killed"
    state = out / "state.safetensors"
    kills = []  # step of the last state at each kill
    for attempt in range(5):
        proc = start(out)
        # wait for a state newer than the one the run starts from, then kill a moment later
        before = state.stat().st_mtime_ns if state.exists() else 0
        t0 = time.monotonic()
        while proc.poll() is None and time.monotonic() - t0 < 300:
            if state.exists() and state.stat().st_mtime_ns != before:
                break
            time.sleep(0.05)
        time.sleep(rng.uniform(0.0, 2.0))
        if attempt < 4 and proc.poll() is None:  # then let it finish
            proc.kill()  # SIGKILL
            proc.wait()
            kills.append(C.read_meta(state)["counters"]["step"])
        else:
            proc.wait(timeout=600)
            assert proc.returncode == 0, proc.stderr.read()[-3000:]
            break
    print("step of the last state at each kill:", kills)
    assert proc.returncode == 0 and len(kills) >= 2, kills
    done = json.loads((out / "result.json").read_text())
    assert done["finished"] and done["step"] == 6
    for name in ("model.safetensors", "best.safetensors"):
        a, b = _params(tmp_path / "full" / name, template), _params(out / name, template)
        for k in a:
            torch.testing.assert_close(a[k], b[k], rtol=1e-5, atol=1e-6, msg=k)
    rows = [list(csv.DictReader(open(d / "metrics.csv"))) for d in (tmp_path / "full", out)]
    assert [(r["kind"], r["step"]) for r in rows[0]] == [(r["kind"], r["step"]) for r in rows[1]]


def test_train_cli_on_the_union_of_two_populations(pop, template, tmp_path):
    """``train --population A --population B``: one run on both (a wider population beside a
    model's own when fine-tuning); every subject of both named once, splits kept."""
    pop.save(tmp_path / "a", template)
    Population("female", tuple(Subject(s.id, s.sex, s.layers.scaled(1.04), {}, s.split)
                               for s in pop)).save(tmp_path / "b", template)
    out = tmp_path / "run"
    r = subprocess.run([sys.executable, "-m", "tailorme", "train", "--population",
                        str(tmp_path / "a"), "--population", str(tmp_path / "b"), "--sex",
                        "female", "--epochs", "1", "--steps-per-epoch", "1", "--quads", "1",
                        "--out", str(out), "--quiet"], capture_output=True, text=True,
                       timeout=240, env=dict(os.environ, OMP_NUM_THREADS="1"))
    assert r.returncode == 0, r.stderr[-3000:]
    prov = C.load_checkpoint(out / "model.safetensors", template).provenance
    assert prov["population"]["source"] == "a+b"
    assert prov["population"]["counts"] == {k: 2 * len(pop.split(k)) for k in ("train", "val", "test")}
    assert prov["n_train"] == 2 * len(pop.split("train"))
    assert sorted(prov["population"]["measurements"]["train"]) == sorted(
        f"{i}-{s.id}" for i in (0, 1) for s in pop.split("train"))


def test_ship_cli(pop, template, tmp_path):
    """``tailorme ship``: the checkpoint plus the latent Gaussian of its training subjects and
    the embedded evaluation; provenance (population record) carried over; a bad --eval-json
    is one line before any work."""
    from tailorme.learn import hierarchy as H
    from tailorme.learn.network import TailorMeNet
    from tailorme.learn.train import population_record

    pop.save(tmp_path / "pop", template)
    torch.manual_seed(0)
    net = TailorMeNet(H.hierarchy(template))
    x = pop.samples()
    net.set_statistics(x.mean(0), x.std(0) + 1e-3, np.full(7, 0.5), np.full(7, 0.1))
    ck = tmp_path / "best.safetensors"
    C.save_checkpoint(ck, net, template, sex="female",
                      provenance=C.provenance(population=population_record(pop, template),
                                              command=["tailorme", "train", "--population",
                                                       str(tmp_path / "pop"), "--cache=/tmp/c"]))
    (tmp_path / "eval.json").write_text(json.dumps({"mae_mm": 1.5, "png": str(tmp_path / "e.png")}))
    (tmp_path / "bad.json").write_text("{not json")

    def run(*args):
        return subprocess.run([sys.executable, "-m", "tailorme.app.cli", "ship", str(ck),
                               *map(str, args)], capture_output=True, text=True, timeout=600)

    bad = run("--out", tmp_path / "x.safetensors", "--eval-json", tmp_path / "bad.json",
              "--population", tmp_path / "pop")
    lines = [ln for ln in bad.stderr.splitlines() if ln.strip()]
    assert bad.returncode == 2 and len(lines) == 1 and "not valid JSON" in lines[0], bad.stderr
    assert not (tmp_path / "x.safetensors").exists()
    out = tmp_path / "female.safetensors"
    res = run("--out", out, "--eval-json", tmp_path / "eval.json", "--population",
              tmp_path / "pop", "--pairs", "8")
    assert res.returncode == 0, res.stderr[-3000:]
    shipped = C.load_checkpoint(out, template)
    mean, cov = shipped.tensors["latent.mean"], shipped.tensors["latent.cov"]
    assert mean.shape == (103,) and cov.shape == (103, 103) and torch.isfinite(cov).all()
    assert torch.allclose(cov, cov.T) and (torch.diagonal(cov) >= 0).all()
    # no path of the machine that made it: the evaluation's, the training command's by name
    assert shipped.meta["extra"]["evaluation"] == {"mae_mm": 1.5, "png": "e.png"}
    assert shipped.provenance["command"] == ["tailorme", "train", "--population", "pop",
                                             "--cache=c"]
    assert str(tmp_path).encode() not in out.read_bytes()
    assert shipped.meta["extra"]["latent_statistics_samples"] == 8 + 4  # pairs + train subjects
    assert shipped.provenance["population"]["hashes"] == \
        population_record(pop, template)["hashes"]
    for k, v in net.state_dict().items():
        assert torch.equal(shipped.model.state_dict()[k], v), k
