"""A simulated CUDA device for checking device discipline on a machine without a GPU.

Inside ``FakeCuda()``, ``torch.device("cuda")`` is accepted everywhere a device is: factory
functions (``torch.zeros(..., device="cuda")``), ``Tensor.to("cuda")`` and ``.cuda()`` make
*fake-CUDA* tensors, which hold their data on the CPU but report ``device == cuda:0``. Every
torch call is then checked the way CUDA checks it:

- an op mixing fake-CUDA and CPU tensors raises (0-dim CPU tensors are allowed, as on CUDA;
  so are CPU index tensors inside ``cuda_tensor[...]``);
- ``.numpy()`` / ``np.asarray`` of a fake-CUDA tensor raises, as for a real one;
- ``.cpu()`` / ``.to("cpu")`` bring a tensor back.

So code that forgets a ``device=`` or mixes a CPU constant into GPU maths fails here exactly as
it would on a GPU, while the numbers computed are the CPU's (a run on fake CUDA must equal the
CPU run). It cannot catch CUDA-only numerics or kernels; the ``gpu``-marked tests do that.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch
from torch.overrides import TorchFunctionMode
from torch.utils._pytree import tree_flatten, tree_map

CUDA = torch.device("cuda", 0)
CPU = torch.device("cpu")


class FakeCudaTensor(torch.Tensor):
    """Marker subclass: a CPU tensor that stands for one on ``cuda:0``."""


def _is_cuda_spec(d) -> bool:
    if isinstance(d, torch.device):
        return d.type == "cuda"
    if isinstance(d, str):
        return d.startswith("cuda")
    return False


def _is_device_spec(d) -> bool:
    return isinstance(d, torch.device) or (
        isinstance(d, str) and (d.startswith("cuda") or d.startswith("cpu"))
    )


def _plain(t):
    return t.as_subclass(torch.Tensor) if isinstance(t, FakeCudaTensor) else t


def _tag(t):
    if isinstance(t, torch.Tensor) and not isinstance(t, (FakeCudaTensor, torch.nn.Parameter)):
        return t.as_subclass(FakeCudaTensor)
    return t


def _untag(t):
    return _plain(t) if isinstance(t, torch.Tensor) else t


_FACTORIES = {
    torch.zeros,
    torch.ones,
    torch.empty,
    torch.full,
    torch.arange,
    torch.linspace,
    torch.logspace,
    torch.eye,
    torch.tensor,
    torch.as_tensor,
    torch.rand,
    torch.randn,
    torch.randint,
    torch.randperm,
    torch.zeros_like,
    torch.ones_like,
    torch.empty_like,
    torch.full_like,
    torch.rand_like,
    torch.randn_like,
    torch.randint_like,
    torch.tril_indices,
    torch.triu_indices,
    torch.Tensor.new_zeros,
    torch.Tensor.new_ones,
    torch.Tensor.new_empty,
    torch.Tensor.new_full,
    torch.Tensor.new_tensor,
}
_DEVICE_GET = torch.Tensor.device.__get__
_IS_CUDA_GET = torch.Tensor.is_cuda.__get__
_INDEXING = {torch.Tensor.__getitem__, torch.Tensor.__setitem__}
_TO_NUMPY = {torch.Tensor.numpy, torch.Tensor.__array__}


class DeviceMismatch(RuntimeError):
    """What CUDA would have raised: an op saw tensors on two devices."""


class FakeCuda(TorchFunctionMode):
    """Context manager: ``cuda`` means fake CUDA until exit (see the module docstring).

    Attributes:
        calls: torch calls seen (a cheap check that the code under test ran inside).
    """

    def __init__(self) -> None:
        super().__init__()
        self.calls = 0

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = dict(kwargs or {})
        self.calls += 1
        if func == _DEVICE_GET:  # a fresh method-wrapper each access: compare, not `is`
            return CUDA if isinstance(args[0], FakeCudaTensor) else CPU
        if func == _IS_CUDA_GET:
            return isinstance(args[0], FakeCudaTensor)
        if func in _TO_NUMPY and isinstance(args[0], FakeCudaTensor):
            raise TypeError(
                "can't convert cuda:0 device type tensor to numpy. "
                "Use Tensor.cpu() to copy the tensor to host memory first."
            )
        if func is torch.Tensor.cuda:
            return _tag(_run(torch.Tensor.cpu, (args[0],), {}))
        if func is torch.Tensor.cpu:
            return _run(func, args, kwargs)
        if func is torch.Tensor.to:
            return self._to(args, kwargs)
        if func in _FACTORIES:
            return self._factory(func, args, kwargs)
        self._check(func, args, kwargs)
        out = _run(func, args, kwargs)
        if _any_fake((args, kwargs)):
            return tree_map(_tag, out)
        return out

    def _to(self, args, kwargs):
        self_t, rest = args[0], list(args[1:])
        target = kwargs.pop("device", None)
        for i, a in enumerate(rest):
            if _is_device_spec(a):
                target, rest[i] = a, CPU
            elif isinstance(a, torch.Tensor):  # .to(other): other's device and dtype
                target, rest[i] = (CUDA if isinstance(a, FakeCudaTensor) else CPU), a.dtype
        out = _run(torch.Tensor.to, (self_t, *rest), kwargs)
        if target is None:
            return _tag(out) if isinstance(self_t, FakeCudaTensor) else out
        if _is_cuda_spec(target):
            # .to() returns self when nothing changes; a CPU tensor moved must be a new object.
            return _tag(out if isinstance(self_t, FakeCudaTensor) else out.clone())
        return _plain(out)

    def _factory(self, func, args, kwargs):
        device = kwargs.get("device")
        if device is not None:
            kwargs["device"] = CPU
            if "generator" in kwargs and _is_cuda_spec(device):
                raise DeviceMismatch(
                    f"{func.__name__}: a CPU generator cannot fill a cuda tensor "
                    "(draw on the CPU, then move the result)"
                )
        out = _run(func, args, kwargs)
        if device is not None:
            return _tag(out) if _is_cuda_spec(device) else _plain(out)
        if func in (torch.tensor, torch.as_tensor) or not _any_fake((args, kwargs)):
            return out  # torch.tensor(x) is a CPU tensor even when x is on CUDA
        return _tag(out)  # *_like and Tensor.new_*: the source's device

    def _check(self, func, args, kwargs):
        if func in _INDEXING:
            base = args[0]
            if not isinstance(base, FakeCudaTensor) and _any_fake(args[1]):
                raise DeviceMismatch(
                    "indexing a cpu tensor with cuda indices: indices should be either on cpu "
                    "or on the same device as the indexed tensor (cpu)"
                )
            if func is torch.Tensor.__setitem__:
                _mixed(func, [base, args[2]])
            return
        leaves, _ = tree_flatten((args, kwargs))
        _mixed(func, leaves)


def _mixed(func, leaves) -> None:
    tensors = [t for t in leaves if isinstance(t, torch.Tensor)]
    fake = [t for t in tensors if isinstance(t, FakeCudaTensor)]
    cpu = [t for t in tensors if not isinstance(t, FakeCudaTensor) and t.dim() > 0]
    if fake and cpu:
        name = getattr(func, "__name__", str(func))
        raise DeviceMismatch(
            f"{name}: expected all tensors to be on the same device, but found at least two "
            f"devices, cuda:0 and cpu (a cpu tensor of shape {tuple(cpu[0].shape)})"
        )


def _any_fake(tree) -> bool:
    leaves, _ = tree_flatten(tree)
    return any(isinstance(t, FakeCudaTensor) for t in leaves)


def _run(func, args, kwargs):
    with torch._C.DisableTorchFunctionSubclass():
        return func(*tree_map(_untag, args), **tree_map(_untag, kwargs))


@contextlib.contextmanager
def fake_cuda() -> Iterator[FakeCuda]:
    """``FakeCuda()`` with ``torch.cuda.is_available()`` true and one device visible inside.

    Example:
        >>> with fake_cuda():
        ...     x = torch.arange(3, device="cuda")
        ...     (x.device.type, (x * 2).cpu().tolist())
        ('cuda', [0, 2, 4])
    """
    saved = torch.cuda.is_available, torch.cuda.device_count
    torch.cuda.is_available, torch.cuda.device_count = (lambda: True), (lambda: 1)
    try:
        with FakeCuda() as mode:
            yield mode
    finally:
        torch.cuda.is_available, torch.cuda.device_count = saved
