"""The fast path's contact with torch's private API, and the denormal setting it keeps."""

from __future__ import annotations

import threading

import torch

from rwm_lab.core.fast_update import (
    FUSED_ADAM_SCHEMA,
    FusedAdam,
    denormals_flushed,
    flushed_denormals,
    fused_adam_,
)


def test_torchs_private_fused_adam_has_the_schema_the_adapter_calls():
    """`torch._fused_adam_` is private: a torch that renames, reorders or retypes its
    arguments fails here, before any controller runs on it."""
    schemas = [str(s) for s in torch._C._jit_get_schemas_for_operator("aten::_fused_adam_")]
    assert FUSED_ADAM_SCHEMA in schemas, "\n".join(schemas)


def _params(seed: int) -> list[torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return [torch.randn(8, 5, generator=g), torch.randn(8, generator=g)]


def test_the_adapter_steps_exactly_as_torch_optim_adam():
    """Three steps through `FusedAdam` (the kernel called directly from the second step on)
    and three through `torch.optim.Adam(fused=True).step()`: bitwise the same weights and
    moments; and within float32 rounding of the unfused implementation (Adam's formula)."""
    ours, theirs, unfused = _params(0), _params(0), _params(0)
    opts = [
        torch.optim.Adam(p, lr=1e-2, fused=fused, eps=1e-8)
        for p, fused in ((ours, True), (theirs, True), (unfused, False))
    ]
    adapter = FusedAdam()
    g = torch.Generator().manual_seed(1)
    for _ in range(3):
        grads = [torch.randn(p.shape, generator=g) for p in ours]
        for ps in (ours, theirs, unfused):
            for p, gr in zip(ps, grads, strict=True):
                p.requires_grad_(True)
                p.grad = gr.clone()
        with torch.no_grad():
            adapter.step(opts[0])
            opts[1].step()
            opts[2].step()
    assert adapter._cache is not None  # the direct call did run
    for a, b, c in zip(ours, theirs, unfused, strict=True):
        assert torch.equal(a, b)
        assert torch.equal(opts[0].state[a]["exp_avg_sq"], opts[1].state[b]["exp_avg_sq"])
        torch.testing.assert_close(a, c, rtol=1e-6, atol=1e-7)
    assert all(float(opts[0].state[p]["step"]) == 3 for p in ours)


def test_fused_adam_moves_a_weight_by_lr_on_its_first_step():
    """Adam's first step is lr * sign(grad) (bias-corrected m / sqrt(v) = +-1)."""
    p, grad = torch.zeros(3), torch.tensor([2.0, -0.5, 1e-3])
    m, v, step = torch.zeros(3), torch.zeros(3), torch.tensor(1.0)
    group = {"lr": 0.1, "betas": (0.9, 0.999), "weight_decay": 0.0, "eps": 1e-12}
    fused_adam_([p], [grad], [m], [v], [step], {**group, "amsgrad": False, "maximize": False})
    torch.testing.assert_close(p, torch.tensor([-0.1, 0.1, -0.1]))


def test_the_denormal_setting_is_kept_as_it_was():
    """configure_process promises flushed denormals for the whole process: an Adam step leaves
    them flushed (it once switched them off after every step); where they were not flushed,
    they are flushed for the kernel only."""

    def check(out: list):
        torch.set_flush_denormal(True)
        with flushed_denormals():
            inside_on = denormals_flushed()
        after_on = denormals_flushed()
        torch.set_flush_denormal(False)
        with flushed_denormals():
            inside_off = denormals_flushed()
        out.append((inside_on, after_on, inside_off, denormals_flushed()))

    out: list = []
    t = threading.Thread(target=check, args=(out,))  # the setting is per thread
    t.start()
    t.join()
    assert out == [(True, True, True, False)]


def test_an_rwm_update_keeps_configure_process_promise():
    from rwm_lab.core.controllers import RWMConfig, RWMController, Transition

    def check(out: list):
        torch.set_flush_denormal(True)  # as configure_process sets it
        c = RWMController(RWMConfig(2, 2, (16, 16)))
        z = torch.ones(2)
        for _ in range(3):
            c.act(z)
            c.update(Transition(z, z, z, torch.ones(2), None, z, False))
        out.append(denormals_flushed())
        torch.set_flush_denormal(False)

    out: list = []
    t = threading.Thread(target=check, args=(out,))
    t.start()
    t.join()
    assert out == [True]
