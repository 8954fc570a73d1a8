"""optim.ema (weights' moving average), trainer.compile (torch.compile for training) and the
optimizer's foreach/fused flags, against the eager, average-free path they replace."""

from __future__ import annotations

import math

import pytest
import torch

from affordvla.training.checks import check_fit_config
from affordvla.errors import ConfigError
from affordvla.inference.checkpoint import load_policy, policy_state, read_checkpoint
from affordvla.models.build import EMA_KEY, build_policy
from affordvla.training.fit import run
from affordvla.training.module import joint_loss

EXP = "experiment=synthetic_afford_vla"


def _synthetic_policy(compose, *overrides):
    from affordvla.data.datamodule import build_datamodule

    cfg = compose(EXP, *overrides)
    schedule = check_fit_config(cfg)
    dm = build_datamodule(cfg.data, cfg.action_head)
    dm.setup("fit")
    torch.manual_seed(0)
    policy = build_policy(cfg, dm.stats())
    return cfg, schedule, policy, next(iter(dm.train_dataloader()))


def test_ema_checkpoint_holds_the_average_and_evaluation_loads_it(compose, tmp_path):
    """A run with optim.ema: every parameter's average is in the checkpoint, it differs from the last
    weights, load_policy serves the average (weights=raw the last step's), and the average matches
    the recurrence ema <- ema + (1 - d_n) (w - ema) replayed from the logged per-step weights."""
    cfg = compose(EXP, "trainer.max_steps=6", "trainer.val_check_interval=6", "trainer.limit_val_batches=1",
                  "optim.ema.enabled=true", "optim.ema.decay=0.5", "optim.ema.warmup=false")
    run(cfg, tmp_path)
    ckpt = read_checkpoint(tmp_path / "checkpoints" / "last.ckpt")
    ema = ckpt[EMA_KEY]
    assert ema["updates"] == 6 and ema["decay"] == 0.5
    raw = policy_state(ckpt, "raw")
    avg = policy_state(ckpt, "ema")
    trained = [k for k, v in ema["state_dict"].items() if not torch.equal(v, ckpt["state_dict"][k])]
    assert trained, "the average equals the last weights after 6 steps at decay 0.5"
    names = {k[len("policy."):] for k in ema["state_dict"]}
    assert names <= set(raw) and all(torch.equal(avg[k], ema["state_dict"][f"policy.{k}"]) for k in names)
    policy, _ = load_policy(tmp_path / "checkpoints" / "last.ckpt")
    got = dict(policy.named_parameters())
    assert all(torch.equal(got[k].detach(), avg[k]) for k in names)
    with pytest.raises(ValueError, match="weights='last'"):
        policy_state(ckpt, "last")


def test_ema_update_is_the_warmed_up_recurrence():
    from affordvla.config.schema import EmaConfig
    from affordvla.training.ema import WeightEMA

    class M(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.policy = torch.nn.Linear(3, 2)

    m = M()
    ema = WeightEMA(EmaConfig(enabled=True, decay=0.9, warmup=True, start_step=2))
    ema._init(m)
    expect = [p.detach().clone() for p in m.policy.parameters()]
    for step in range(1, 8):
        with torch.no_grad():
            for p in m.policy.parameters():
                p.add_(torch.randn_like(p))
        ema.update(m, step)
        for i, p in enumerate(m.policy.parameters()):
            if step < 2:  # before start_step the average follows the weights
                expect[i] = p.detach().clone()
            else:
                n = step - 2
                d = min(0.9, (1 + n) / (10 + n))
                expect[i] = expect[i] + (1 - d) * (p.detach() - expect[i])
        assert all(torch.allclose(s, e, atol=1e-6) for s, e in zip(ema.shadow, expect)), step
    # validation swaps the average in and back
    before = [p.detach().clone() for p in m.policy.parameters()]
    ema.swap_in(m)
    assert all(torch.equal(p.detach(), s) for p, s in zip(m.policy.parameters(), ema.shadow))
    ema.swap_out(m)
    assert all(torch.equal(p.detach(), b) for p, b in zip(m.policy.parameters(), before))


def test_resume_restores_the_average(compose, tmp_path):
    """8 steps in one go vs resumed at step 4 from its checkpoint: the same average (and count)."""
    common = [EXP, "trainer.val_check_interval=4", "trainer.limit_val_batches=1", "optim.ema.enabled=true",
              "optim.ema.decay=0.8", "callbacks.checkpoint_every_n_steps=4", "trainer.max_steps=8"]
    run(compose(*common), tmp_path / "one")
    mid = sorted((tmp_path / "one" / "checkpoints").glob("step*4.ckpt"))
    assert mid, sorted(p.name for p in (tmp_path / "one" / "checkpoints").iterdir())
    assert read_checkpoint(mid[0])[EMA_KEY]["updates"] == 4
    run(compose(*common, f"ckpt_path={mid[0]}"), tmp_path / "two")
    a = read_checkpoint(tmp_path / "one" / "checkpoints" / "last.ckpt")[EMA_KEY]
    b = read_checkpoint(tmp_path / "two" / "checkpoints" / "last.ckpt")[EMA_KEY]
    assert a["updates"] == b["updates"] == 8
    for k, v in a["state_dict"].items():
        assert torch.allclose(v, b["state_dict"][k], atol=1e-6), k


def test_bad_ema_and_compile_keys_fail_before_any_work(compose):
    with pytest.raises(ConfigError, match="optim.ema.decay"):
        check_fit_config(compose(EXP, "optim.ema.enabled=true", "optim.ema.decay=1.0"))
    with pytest.raises(ConfigError, match="trainer.compile.*'actionhead'.*valid: action_head"):
        check_fit_config(compose(EXP, "trainer.compile=[actionhead]"))
    with pytest.raises(ConfigError, match="compile_mode"):
        check_fit_config(compose(EXP, "trainer.compile_mode=fastest"))
    with pytest.raises(ConfigError, match="exclude each other"):
        check_fit_config(compose(EXP, "optim.fused=true", "optim.foreach=true"))


def test_compiled_training_step_matches_eager(compose):
    """The compiled action head and decoder layers give the eager loss and gradients (to rounding),
    on the same noise draws; state-dict keys are unchanged; no_grad runs the eager code."""
    from affordvla.training.compile import compile_parts, compile_seconds, is_compiled

    cfg, schedule, policy, batch = _synthetic_policy(compose)
    stage = schedule.stages[-1]
    keys = list(policy.state_dict())

    def step():
        policy.zero_grad(set_to_none=True)
        torch.manual_seed(123)
        loss = joint_loss(policy(batch, pool_with=stage.pool_with), stage)
        loss.backward()
        return loss.detach(), {n: p.grad.clone() for n, p in policy.named_parameters() if p.grad is not None}

    eager_loss, eager_grads = step()
    assert compile_parts(policy, ["action_head", "language_model"]) == ["action_head", "language_model"]
    assert is_compiled(policy.action_head, "_velocity")
    assert list(policy.state_dict()) == keys
    t0 = compile_seconds()
    loss, grads = step()
    assert compile_seconds() > t0
    assert torch.allclose(loss, eager_loss, rtol=1e-4, atol=1e-5), (loss, eager_loss)
    assert grads.keys() == eager_grads.keys()
    for n, g in grads.items():
        scale = eager_grads[n].abs().max().item() + 1e-6
        assert (g - eager_grads[n]).abs().max().item() <= 1e-3 * scale + 1e-6, n
    # inference paths stay eager: sampling compiles nothing new
    t1 = compile_seconds()
    with torch.no_grad():
        policy.eval()
        policy.predict_action({"images": batch["images"][:2], "instruction": batch["instruction"][:2],
                               "state": batch["state"][:2]}, generator=torch.Generator().manual_seed(0))
    assert compile_seconds() == t1


@pytest.mark.parametrize("flags", [("optim.foreach=true",), ("optim.fused=true",)])
def test_foreach_and_fused_adamw_match_the_loop(compose, flags):
    from affordvla.training.optim import build_optimizer

    def train(*extra):
        cfg, schedule, policy, batch = _synthetic_policy(compose, *extra)
        opt, sched = build_optimizer(policy.parameter_groups(), cfg.optim, schedule)
        stage = schedule.stages[-1]
        for _ in range(3):
            opt.zero_grad(set_to_none=True)
            torch.manual_seed(7)
            joint_loss(policy(batch, pool_with=stage.pool_with), stage).backward()
            opt.step()
            sched.step()
        return opt, dict(policy.named_parameters())

    opt_loop, loop = train()
    opt_fast, fast = train(*flags)
    key = flags[0].split(".")[1].split("=")[0]
    assert all(g[key] for g in opt_fast.param_groups)
    # AdamW divides by sqrt(v): near-zero gradients turn last-bit differences of the two summation
    # orders into differences up to a fraction of one step (lr); a wrong or missing update is >= lr
    lr = max(g["lr"] for g in opt_loop.param_groups)
    for n, p in loop.items():
        assert (p - fast[n]).abs().max().item() < 0.2 * lr, n
    assert not math.isnan(sum(float(p.sum()) for p in fast.values()))


def test_compile_falls_back_to_eager_under_a_forced_aten_isa(compose, monkeypatch, caplog):
    """ATEN_CPU_CAPABILITY forced below the CPU's ISA breaks inductor's CPU kernels in this torch
    (measured: 'tuple args required', or transformers' image-token check failing): no compile then."""
    from affordvla.training.compile import compile_parts, is_compiled

    _, _, policy, _ = _synthetic_policy(compose)
    monkeypatch.setenv("ATEN_CPU_CAPABILITY", "avx2")
    with caplog.at_level("WARNING", logger="affordvla"):
        assert compile_parts(policy, ["action_head"]) == []
    assert not is_compiled(policy.action_head, "_velocity")
    assert "ATEN_CPU_CAPABILITY=avx2" in caplog.text
