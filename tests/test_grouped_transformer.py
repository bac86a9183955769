"""The grouped decoder (model/grouped_transformer.py): G decoders computed as one."""

from __future__ import annotations

import torch

from model.grouped_transformer import GroupedDecoder


def _single_group(decoder: GroupedDecoder, g: int) -> GroupedDecoder:
    layers = len(decoder.layers)
    layer = decoder.layers[0]
    single = GroupedDecoder(1, layers, layer.norm1.weight.shape[-1], layer.self_attn.heads,
                            layer.linear1.weight.shape[-1], 0.0)
    single.load_state_dict({k: v[g : g + 1] for k, v in decoder.state_dict().items()})
    return single.eval()


def test_each_group_is_an_independent_decoder():
    torch.manual_seed(0)
    decoder = GroupedDecoder(groups=3, layers=2, dim=8, heads=2, ffn_dim=16, dropout=0.1).eval()
    target, memory = torch.randn(3, 4, 2, 8), torch.randn(3, 4, 5, 8)
    with torch.no_grad():
        together = decoder(target, memory)
        for g in range(3):
            alone = _single_group(decoder, g)(target[g : g + 1], memory[g : g + 1])
            torch.testing.assert_close(together[g : g + 1], alone, rtol=1e-5, atol=1e-6)


def test_groups_and_layers_draw_their_own_initial_weights():
    torch.manual_seed(0)
    decoder = GroupedDecoder(groups=2, layers=2, dim=8, heads=2, ffn_dim=16, dropout=0.0)
    w = [layer.linear1.weight for layer in decoder.layers]
    assert not torch.equal(w[0][0], w[0][1]) and not torch.equal(w[0][0], w[1][0])


def test_gradient_of_one_group_leaves_the_others_alone():
    torch.manual_seed(0)
    decoder = GroupedDecoder(groups=3, layers=1, dim=8, heads=2, ffn_dim=16, dropout=0.0)
    out = decoder(torch.randn(3, 2, 2, 8), torch.randn(3, 2, 5, 8))
    out[1].sum().backward()
    grad = decoder.layers[0].linear1.weight.grad
    assert grad[1].abs().sum() > 0 and grad[0].abs().sum() == 0 and grad[2].abs().sum() == 0
