"""Every scan path equals the sequential reference (fp32, 1e-5 relative), forward and gradients."""
import pytest
import torch

from model.nn.ops import scan_cpu
from model.nn.ops.scan import mamba_ssm_available, selective_scan

# (B, L, E, N) shapes the default model uses (batch 2 = both directions fused; E = 2 * width):
# temporal E1/D2 (96, 256), E2/D1 (48, 512), M (24, 1024); spatial tokens 128/256/512 with E 192/96/48.
SHAPES = [(2, 96, 256, 16), (2, 48, 512, 16), (2, 24, 1024, 16), (2, 128, 192, 16), (2, 256, 96, 16), (2, 512, 48, 16),
          (3, 7, 33, 5)]

PATHS = ["torch", "kernel"] + ([pytest.param("cuda", marks=pytest.mark.cuda)] if mamba_ssm_available() else [])


def inputs(B, L, E, N, seed=0, per_sample_A=False, device="cpu"):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(B, L, E, generator=g)
    delta = torch.nn.functional.softplus(torch.randn(B, L, E, generator=g) - 2)
    A = -torch.exp(torch.randn(B if per_sample_A else 1, E, N, generator=g) * 0.5)
    A = A if per_sample_A else A[0]
    Bm = torch.randn(B, L, N, generator=g)
    Cm = torch.randn(B, L, N, generator=g)
    D = torch.randn(E, generator=g)
    return [t.to(device).requires_grad_() for t in (x, delta, A, Bm, Cm, D)]


def rel(a, b):
    return ((a - b).abs().max() / b.abs().max().clamp_min(1e-12)).item()


@pytest.mark.parametrize("path", PATHS)
@pytest.mark.parametrize("shape", SHAPES)
def test_path_matches_reference(path, shape):
    if path == "kernel" and not scan_cpu.available():
        pytest.skip(f"compiled kernel unavailable: {scan_cpu.unavailable_reason()}")
    device = "cuda" if path == "cuda" else "cpu"
    args = inputs(*shape, per_sample_A=shape[0] == 2, device=device)
    ref_args = [a.detach().double().requires_grad_() for a in args]
    y_ref = selective_scan(*ref_args, path="reference")
    gy = torch.randn(y_ref.shape, generator=torch.Generator().manual_seed(1), dtype=torch.float64).to(device)
    g_ref = torch.autograd.grad(y_ref, ref_args, gy)
    y = selective_scan(*args, path=path)
    g = torch.autograd.grad(y, args, gy.float())
    assert rel(y.double(), y_ref) < 1e-5
    for name, a, b in zip("x delta A B C D".split(), g, g_ref):
        assert rel(a.double(), b) < 1e-5, name


def test_auto_and_fast_choose_a_compiled_or_torch_path():
    args = inputs(2, 10, 8, 4)
    y1 = selective_scan(*args, path="auto")
    y2 = selective_scan(*args, path="torch")
    assert torch.allclose(y1, y2, atol=1e-5)
    with pytest.raises(ValueError):
        selective_scan(*args, path="nope")


def test_torch_path_under_bf16_autocast_scans_in_float32():
    """What a GPU without mamba_ssm trains with: under autocast delta / B / C come in bf16; the torch path
    scans in float32 (autocast off inside), returns x's dtype, and its gradients are the fp32 ones of the
    rounded inputs."""
    x, delta, A, Bm, Cm, _ = inputs(2, 24, 40, 16)
    low = [t.detach().to(torch.bfloat16).requires_grad_() for t in (delta, Bm, Cm)]
    with torch.autocast("cpu", dtype=torch.bfloat16):
        y = selective_scan(x, low[0], A, low[1], low[2], path="torch")
    assert y.dtype == torch.float32
    g = torch.autograd.grad(y.sum(), [x, A, *low])
    assert [t.dtype for t in g] == [torch.float32, torch.float32] + [torch.bfloat16] * 3
    ref_in = [x.detach().requires_grad_(), A.detach().requires_grad_()] + [t.detach().float().requires_grad_() for t in low]
    y_ref = selective_scan(ref_in[0], ref_in[2], ref_in[1], ref_in[3], ref_in[4], path="reference")
    assert rel(y.detach(), y_ref.detach()) < 1e-5
    g_ref = torch.autograd.grad(y_ref.sum(), ref_in)
    for a, b in zip(g[:2], g_ref[:2]):
        assert rel(a, b) < 1e-4
