"""resample_labels: pixel-centre-aligned nearest sampling between grids (consistency with a naive
loop written from the op's own definition, and with torch's nearest-exact)."""

import pytest
import torch

from ovmap.errors import InputError
from ovmap.ops.image import resample_labels


def _naive(labels, size, K_src=None, K_dst=None):
    h, w = labels.shape
    out = torch.zeros(size, dtype=labels.dtype)
    for v in range(size[0]):
        for u in range(size[1]):
            if K_src is None:
                x, y = (u + 0.5) * w / size[1] - 0.5, (v + 0.5) * h / size[0] - 0.5
            else:
                p = (
                    K_src.double()
                    @ torch.linalg.inv(K_dst.double())
                    @ torch.tensor([u, v, 1.0]).double()
                )
                x, y = float(p[0] / p[2]), float(p[1] / p[2])
            su, sv = (
                int(torch.floor(torch.tensor(x + 0.5))),
                int(torch.floor(torch.tensor(y + 0.5))),
            )
            if 0 <= su < w and 0 <= sv < h:
                out[v, u] = labels[sv, su]
    return out


@pytest.mark.parametrize("src,dst", [((12, 16), (6, 8)), ((6, 8), (13, 17)), ((9, 7), (5, 11))])
def test_scaling_equals_naive_and_nearest_exact(src, dst):
    g = torch.Generator().manual_seed(0)
    lab = torch.randint(0, 9, src, generator=g, dtype=torch.int32)
    out = resample_labels(lab, dst)
    assert torch.equal(out, _naive(lab, dst))
    exact = torch.nn.functional.interpolate(lab[None, None].float(), size=dst, mode="nearest-exact")
    assert torch.equal(out, exact[0, 0].to(lab.dtype))


def test_intrinsics_equal_naive_and_match_scaling_for_scaled_K():
    g = torch.Generator().manual_seed(1)
    lab = torch.randint(0, 9, (24, 32), generator=g, dtype=torch.int64)
    K_dst = torch.tensor([[10.0, 0, 7.5], [0, 10.0, 5.5], [0, 0, 1]])  # 16×12 grid
    K_src = K_dst.clone()
    K_src[:2] *= 2
    K_src[:2, 2] += 0.5  # pixel centres: u' = 2u + 0.5
    out = resample_labels(lab, (12, 16), K_src, K_dst)
    assert torch.equal(out, _naive(lab, (12, 16), K_src, K_dst))
    assert torch.equal(out, resample_labels(lab, (12, 16)))


def test_intrinsics_other_principal_point_and_outside_is_zero():
    lab = torch.arange(1, 1 + 6 * 8).reshape(6, 8)
    K_src = torch.tensor([[4.0, 0, 3.5], [0, 4.0, 2.5], [0, 0, 1]])
    K_dst = torch.tensor([[4.0, 0, 1.5], [0, 4.0, 2.5], [0, 0, 1]])  # shifted by 2 columns
    out = resample_labels(lab, (6, 8), K_src, K_dst)
    assert torch.equal(out, _naive(lab, (6, 8), K_src, K_dst))
    assert torch.equal(out[:, :6], lab[:, 2:]) and bool((out[:, 6:] == 0).all())


def test_batched_and_errors():
    lab = torch.randint(0, 5, (3, 8, 8))
    out = resample_labels(lab, (4, 4))
    assert out.shape == (3, 4, 4) and torch.equal(out[1], resample_labels(lab[1], (4, 4)))
    with pytest.raises(InputError, match="integer"):
        resample_labels(lab.float(), (4, 4))
    with pytest.raises(InputError, match="both"):
        resample_labels(lab[0], (4, 4), K_src=torch.eye(3))
    with pytest.raises(InputError, match=r"\(H, W\)"):
        resample_labels(torch.zeros(8, dtype=torch.int64), (4, 4))
