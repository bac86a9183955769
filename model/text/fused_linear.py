"""BERT's linear layers on oneDNN, with the bias and the exact GELU fused into the product.

A frozen encoder's float32 time on the CPU is its linear layers' matrix products. torch sends
an `nn.Linear` to the BLAS it was built with (MKL in the PyPI wheels), and MKL picks its code
path by CPU vendor, not only by the instructions the CPU has (Agner Fog, "Intel's 'cripple
AMD' function", https://www.agner.org/optimize/blog/read.php?i=49). On an AMD CPU with
AVX-512 its float32 product runs at less than half of oneDNN's: on a 2-core AMD EPYC VM of the
Zen 5 family, 91 GFLOP/s for a 1024x1024 product on one thread through MKL, 205 through
oneDNN's AVX-512 kernels. oneDNN, which torch ships beside MKL, chooses by the instructions the
CPU reports (https://uxlfoundation.github.io/oneDNN/dev_guide_cpu_dispatcher_control.html).

`torch.ops.mkldnn._linear_pointwise` is the oneDNN op into which torch's own compiler
(inductor, with frozen weights) fuses a linear layer and its activation on the CPU. Through
it, the bias is added in the product's epilogue instead of being copied into the output
first, and BERT's exact GELU is applied there too, instead of one more pass over the
intermediate activations: on MiniLM's texts of ~300 word pieces one thread embeds 1.9x as
many texts per second, with vectors within 2e-7 cosine of MKL's (summation order only).

The op has no backward formula, which a frozen encoder never needs.
"""

from __future__ import annotations

import platform

import torch
import torch.nn as nn


def available() -> bool:
    """Whether this torch has oneDNN's fused linear op on this CPU. Only x86 is taken: there
    oneDNN's kernels are the ones torch itself uses for reduced precision."""
    return (platform.machine().lower() in ("x86_64", "amd64")
            and torch.backends.mkldnn.is_available()
            and hasattr(torch.ops.mkldnn, "_linear_pointwise"))


class OneDNNLinear(nn.Module):
    """y = activation(x W^T + b) through oneDNN; activation "none" or the exact (erf) "gelu"."""

    def __init__(self, linear: nn.Linear, activation: str = "none") -> None:
        super().__init__()
        self.weight = linear.weight  # the same tensors: nothing is copied or converted
        self.bias = linear.bias
        self.activation = activation

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # The last argument names the GELU's formula: "none" is erf, "tanh" the approximation.
        algorithm = "none" if self.activation == "gelu" else ""
        return torch.ops.mkldnn._linear_pointwise(x, self.weight, self.bias, self.activation, [], algorithm)

    def extra_repr(self) -> str:
        return f"in_features={self.weight.shape[1]}, out_features={self.weight.shape[0]}, activation={self.activation}"


def fuse_bert_linears(model: nn.Module) -> int:
    """Swap every `nn.Linear` under `model` for a OneDNNLinear, folding the exact GELU of BERT's
    intermediate layers (dense, then intermediate_act_fn) into their product; returns how many
    layers were swapped."""
    from transformers.activations import GELUActivation

    swapped = 0
    for module in list(model.modules()):
        for name, child in list(module.named_children()):
            if isinstance(child, nn.Linear):
                setattr(module, name, OneDNNLinear(child))
                swapped += 1
        # GELUActivation is erf GELU, through torch or its own formula of the same function;
        # BERT's other activations (tanh approximations, ReLU) stay unfused where they are.
        if type(getattr(module, "intermediate_act_fn", None)) is GELUActivation \
                and isinstance(getattr(module, "dense", None), OneDNNLinear):
            module.dense.activation = "gelu"
            module.intermediate_act_fn = nn.Identity()
    return swapped
