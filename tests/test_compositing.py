import math

import torch

from voxfuse.rendering.compositing import composite, composite_reference, composite_weights
from voxfuse.types import Samples


def packed(t_per_ray, step=1.0, dtype=torch.float64):
    ts, ids = [], []
    for r, ts_r in enumerate(t_per_ray):
        ts += ts_r
        ids += [r] * len(ts_r)
    t = torch.tensor(ts, dtype=dtype)
    return Samples(torch.zeros(len(ts), 3, dtype=dtype), t, torch.full_like(t, step), torch.tensor(ids, dtype=torch.long), len(t_per_ray))


def test_three_rays_by_hand():
    # ray 0: s = (0, ln 2, ln 2) -> T = (1, 1, 1/2), alpha = (0, 1/2, 1/2), w = (0, 1/2, 1/4)
    # ray 1: no samples -> opacity 0, colour = background
    # ray 2: one sample with s = ln 4 -> w = 3/4
    s = packed([[1.0, 2.0, 3.0], [], [5.0]])
    sigma = torch.tensor([0.0, math.log(2), math.log(2), math.log(4)], dtype=torch.float64)
    rgb = torch.tensor([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0], [1.0, 1.0, 1.0]], dtype=torch.float64)
    bg = torch.tensor([0.0, 0.0, 0.0], dtype=torch.float64)
    out = composite(s, sigma, rgb, bg)
    torch.testing.assert_close(out.weights, torch.tensor([0.0, 0.5, 0.25, 0.75], dtype=torch.float64))
    torch.testing.assert_close(out.opacity, torch.tensor([0.75, 0.0, 0.75], dtype=torch.float64))
    torch.testing.assert_close(out.rgb[0], torch.tensor([0.0, 0.5, 0.25], dtype=torch.float64))
    torch.testing.assert_close(out.rgb[1], bg)
    torch.testing.assert_close(out.depth, torch.tensor([0.5 * 2 + 0.25 * 3, 0.0, 0.75 * 5], dtype=torch.float64))


def test_constant_slab_matches_closed_form():
    # A slab of constant density sigma and length L has opacity 1 - exp(-sigma L), however it is cut.
    sigma0, length, n = 0.7, 2.0, 400
    step = length / n
    s = packed([[(i + 0.5) * step for i in range(n)]], step=step)
    out = composite(s, torch.full((n,), sigma0, dtype=torch.float64), torch.ones(n, 3, dtype=torch.float64))
    assert abs(out.opacity.item() - (1 - math.exp(-sigma0 * length))) < 1e-12


def test_background_fills_the_transparent_rest():
    s = packed([[0.5]])
    out = composite(s, torch.tensor([math.log(2)], dtype=torch.float64), torch.zeros(1, 3, dtype=torch.float64),
                    torch.ones(3, dtype=torch.float64))
    torch.testing.assert_close(out.rgb[0], torch.full((3,), 0.5, dtype=torch.float64))


def test_fast_matches_reference_forward_and_backward():
    g = torch.Generator().manual_seed(0)
    s = packed([sorted(torch.rand(k, generator=g).tolist()) for k in (5, 0, 9, 1, 13)], step=0.1)
    n = len(s)
    sigma = (torch.rand(n, generator=g, dtype=torch.float64) * 8).requires_grad_()
    rgb = torch.rand(n, 3, generator=g, dtype=torch.float64).requires_grad_()
    bg = torch.tensor([0.2, 0.5, 0.9], dtype=torch.float64)
    fast, ref = composite(s, sigma, rgb, bg), composite_reference(s, sigma, rgb, bg)
    for a, b in ((fast.rgb, ref.rgb), (fast.depth, ref.depth), (fast.opacity, ref.opacity), (fast.weights, ref.weights)):
        torch.testing.assert_close(a, b)
    loss = lambda o: (o.rgb**2).sum() + o.depth.sum() + (o.opacity**3).sum()  # noqa: E731
    g_fast = torch.autograd.grad(loss(fast), (sigma, rgb))
    g_ref = torch.autograd.grad(loss(ref), (sigma, rgb))
    for a, b in zip(g_fast, g_ref):
        torch.testing.assert_close(a, b)


def test_gradcheck_float64():
    s = packed([[0.1, 0.3, 0.4], [0.2], [0.5, 0.9]], step=0.2)
    sigma = torch.rand(6, dtype=torch.float64, requires_grad=True)
    rgb = torch.rand(6, 3, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda a, b: composite(s, a, b, torch.ones(3, dtype=torch.float64)).rgb, (sigma, rgb))


def test_weights_of_many_rays_do_not_lose_precision():
    # 2000 rays of 200 dense samples: the float64 running sum must not leak between rays.
    s = packed([[i * 0.01 for i in range(200)] for _ in range(2000)], step=0.01)
    w = composite_weights(torch.full((len(s),), 50.0) * s.deltas.float(), s.ray_ids, s.n_rays)
    first = w.view(2000, 200)[:, 0]
    torch.testing.assert_close(first, torch.full((2000,), 1 - math.exp(-0.5)))
