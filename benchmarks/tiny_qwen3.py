"""A tiny random Qwen3 checkpoint in the layout of a real one (config, weights, fast tokenizer).

For what needs the Qwen3 path without 0.6-8 B parameters on disk: the GPU check and the
throughput benchmark's --tiny. Word-level vocabulary of the scene-graph serialisers' words;
every sequence ends with <|endoftext|>, as Qwen3-Embedding's tokenizer does.
"""

from __future__ import annotations

from pathlib import Path

WORDS = (
    "ego car truck bus trailer pedestrian cyclist motorcycle bicycle barrier cone is are near far very "
    "close super safety hazard collision visible to left right of in front side rear direct behind ahead "
    "moving parked stopped standing the a and with lane same direction oncoming crossing barely partly "
    "mostly fully represent driving scene for planning instruct query at"
).split()


def write_tiny_qwen3(out: Path, *, hidden_size: int = 64, layers: int = 2, seed: int = 0) -> Path:
    import torch
    from tokenizers import Tokenizer, models, normalizers, pre_tokenizers, processors
    from transformers import PreTrainedTokenizerFast, Qwen3Config, Qwen3Model

    out = Path(out)
    vocab = {"<|endoftext|>": 0, "<unk>": 1}
    for w in WORDS:
        vocab.setdefault(w, len(vocab))
    tok = Tokenizer(models.WordLevel(vocab, unk_token="<unk>"))
    tok.normalizer = normalizers.Lowercase()
    tok.pre_tokenizer = pre_tokenizers.Whitespace()
    tok.post_processor = processors.TemplateProcessing(single="$A <|endoftext|>", special_tokens=[("<|endoftext|>", 0)])
    PreTrainedTokenizerFast(tokenizer_object=tok, pad_token="<|endoftext|>", eos_token="<|endoftext|>",
                            unk_token="<unk>", padding_side="left").save_pretrained(out)
    config = Qwen3Config(vocab_size=len(vocab), hidden_size=hidden_size, num_hidden_layers=layers,
                         num_attention_heads=4, num_key_value_heads=2, head_dim=hidden_size // 4,
                         intermediate_size=2 * hidden_size, max_position_embeddings=1024,
                         pad_token_id=0, eos_token_id=0, bos_token_id=0)
    torch.manual_seed(seed)
    Qwen3Model(config).save_pretrained(out)
    return out
