"""Shared test setup: headless rendering and the repository root on sys.path."""
import os
import sys

os.environ.setdefault("HF_HUB_OFFLINE", "1")  # tests never wait on the network
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def tiny_clip(folder, layers: int = 2):
    """A randomly initialised CLIP text model of the real class and an offline BPE tokenizer, saved
    to `folder` (the CLIP loading path tested without the hub); returns (model in eval mode, tokenizer)."""
    import string

    import torch
    from transformers import CLIPTextConfig, CLIPTextModel, CLIPTokenizer
    chars = list(string.ascii_lowercase) + list(",.!?")
    vocab = {c: i for i, c in enumerate(chars)}
    vocab.update({c + "</w>": len(chars) + i for i, c in enumerate(chars)})
    for token in ("pu", "pus", "push</w>", "<|startoftext|>", "<|endoftext|>"):
        vocab[token] = len(vocab)
    tok = CLIPTokenizer(vocab=vocab, merges=[("p", "u"), ("pu", "s"), ("pus", "h</w>")])
    cfg = CLIPTextConfig(vocab_size=len(vocab), hidden_size=32, intermediate_size=64, num_hidden_layers=layers,
                         num_attention_heads=4, max_position_embeddings=77, bos_token_id=vocab["<|startoftext|>"],
                         eos_token_id=vocab["<|endoftext|>"], pad_token_id=vocab["<|endoftext|>"])
    torch.manual_seed(0)
    CLIPTextModel(cfg).save_pretrained(folder)
    tok.save_pretrained(folder)
    return CLIPTextModel.from_pretrained(folder).eval(), tok
