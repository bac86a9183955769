"""MiniLM's linear layers on oneDNN (model/text/fused_linear.py): the same vectors and key."""

from __future__ import annotations

import platform

import numpy as np
import pytest
import torch

from model.config import TextConfig
from model.text import load_encoder
from model.text.encoder import cpu_runs_in_hardware
from model.text.fused_linear import OneDNNLinear, available, fuse_bert_linears

ON_X86 = platform.machine().lower() in ("x86_64", "amd64")

# Scene-graph-like texts of many lengths, so that batches of 4 are padded unevenly.
TEXTS = [
    f"ego; {' '.join(f'{kind} {i} is {where} of the ego and {how};' for i in range(n))}"
    for n, kind, where, how in [
        (1, "car", "in front", "moving"), (7, "truck", "left", "stopped"), (3, "pedestrian", "behind", "standing"),
        (12, "bus", "right", "parked"), (2, "bicycle", "ahead", "moving"), (25, "car", "near", "moving"),
        (5, "motorcycle", "far left", "stopped"), (9, "car", "behind right", "moving"), (40, "truck", "near", "moving"),
    ]
]


def test_the_fused_op_exists_on_x86():
    # CI runs on x86: without the op the default path would silently be MKL's again.
    if not ON_X86:
        pytest.skip(f"oneDNN's fused linear is used on x86 only; this machine is {platform.machine()}")
    assert available()


@pytest.mark.skipif(not available(), reason="no oneDNN fused linear op in this torch on this CPU")
@pytest.mark.parametrize("bias", [True, False])
@pytest.mark.parametrize("activation", ["none", "gelu"])
def test_one_dnn_linear_is_linear_then_the_exact_gelu(bias, activation):
    torch.manual_seed(0)
    linear = torch.nn.Linear(48, 80, bias=bias)
    fused = OneDNNLinear(linear, activation)
    for x in (torch.randn(7, 48), torch.randn(3, 11, 48)):  # 2-d and BERT's [batch, tokens, hidden]
        with torch.inference_mode():
            want = linear(x)
            if activation == "gelu":
                want = torch.nn.functional.gelu(want)  # erf, BERT's "gelu"
            got = fused(x)
        assert got.shape == want.shape
        torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)


@pytest.mark.skipif(not available(), reason="no oneDNN fused linear op in this torch on this CPU")
def test_every_bert_linear_is_swapped_and_only_the_exact_gelu_folded():
    from transformers import BertConfig, BertModel

    def tiny(act: str):
        torch.manual_seed(0)
        config = BertConfig(vocab_size=50, hidden_size=32, num_hidden_layers=2, num_attention_heads=4,
                            intermediate_size=64, hidden_act=act, max_position_embeddings=64)
        return BertModel(config).eval()

    ids = torch.randint(0, 50, (3, 17))
    mask = torch.ones_like(ids)
    mask[1, 9:] = 0
    for act, folded in [("gelu", True), ("gelu_new", False), ("relu", False)]:
        plain, fused = tiny(act), tiny(act)
        linears = sum(isinstance(m, torch.nn.Linear) for m in plain.modules())
        assert fuse_bert_linears(fused) == linears
        assert not any(isinstance(m, torch.nn.Linear) for m in fused.modules())
        for layer in fused.encoder.layer:
            assert (layer.intermediate.dense.activation == "gelu") is folded
            assert isinstance(layer.intermediate.intermediate_act_fn, torch.nn.Identity) is folded
        with torch.inference_mode():
            want = plain(input_ids=ids, attention_mask=mask).last_hidden_state
            got = fused(input_ids=ids, attention_mask=mask).last_hidden_state
        torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-5, msg=f"hidden_act {act}")


@pytest.mark.skipif(not available(), reason="no oneDNN fused linear op in this torch on this CPU")
def test_minilm_float32_vectors_and_key_are_mkls_within_rounding():
    fused = load_encoder(TextConfig(batch_size=4), device="cpu")
    plain = load_encoder(TextConfig(batch_size=4), device="cpu")
    plain.fused_linears = False
    assert fused.key == plain.key
    a, b = fused.encode(TEXTS, processes=1), plain.encode(TEXTS, processes=1)
    assert fused.fused_linears is True and plain.fused_linears is False
    assert any(isinstance(m, OneDNNLinear) for m in fused._load().modules())
    assert not any(isinstance(m, OneDNNLinear) for m in plain._load().modules())
    cosine = (a * b).sum(axis=1)
    # The bound for "the same embeddings" is 1e-5; summation order gives ~1e-7.
    assert cosine.min() > 1 - 1e-6, cosine.min()
    assert np.abs(a - b).max() < 1e-4


@pytest.mark.skipif(not cpu_runs_in_hardware("bfloat16"), reason="this CPU runs no bfloat16 in hardware")
def test_reduced_precision_keeps_its_own_path():
    # bfloat16's products already run on oneDNN; fusing them would change its vectors.
    assert load_encoder(TextConfig(dtype="bfloat16"), device="cpu").fused_linears is False
