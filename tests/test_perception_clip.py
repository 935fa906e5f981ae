"""CLIP-family backends on tiny randomly initialised models the test builds and saves itself.

Real loading code (``from_pretrained`` of a local directory, ``AutoTokenizer``), real forward
passes, real shapes; the reference for the embeddings is the model's own ``get_*_features``.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

pytest.importorskip("transformers")
pytest.importorskip("tokenizers")

from embodiedsplat.errors import ConfigError  # noqa: E402
from embodiedsplat.frame import Frame, Intrinsics  # noqa: E402
from embodiedsplat.perception import create_perception  # noqa: E402

WORDS = ["a", "photo", "of", "cat", "dog", "mug", "chair", "table", "the", "."]


def _tokenizer(eos_id_holder: dict):
    from tokenizers import Tokenizer, models, pre_tokenizers, processors
    from transformers import PreTrainedTokenizerFast

    vocab = {"<pad>": 0, "<unk>": 1, "<s>": 2, "</s>": 3}
    for w in WORDS:
        vocab[w] = len(vocab)
    tok = Tokenizer(models.WordLevel(vocab, unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.Sequence([pre_tokenizers.Whitespace(), pre_tokenizers.Punctuation()])
    tok.post_processor = processors.TemplateProcessing(
        single="<s> $A </s>", special_tokens=[("<s>", 2), ("</s>", 3)]
    )
    eos_id_holder["eos"] = 3
    return PreTrainedTokenizerFast(
        tokenizer_object=tok, bos_token="<s>", eos_token="</s>", pad_token="<pad>", unk_token="<unk>"
    ), len(vocab)


def _save_tiny(tmp_path, family: str):
    from transformers import CLIPConfig, CLIPModel, SiglipConfig, SiglipModel

    ids = {}
    tokenizer, vocab_size = _tokenizer(ids)
    text = dict(vocab_size=vocab_size, hidden_size=32, intermediate_size=48, num_hidden_layers=2,
                num_attention_heads=4, max_position_embeddings=16, eos_token_id=ids["eos"], pad_token_id=0,
                bos_token_id=2)
    vision = dict(hidden_size=32, intermediate_size=48, num_hidden_layers=2, num_attention_heads=4,
                  image_size=32, patch_size=8)
    torch.manual_seed(0)
    if family == "clip":
        model = CLIPModel(CLIPConfig(text_config=text, vision_config=vision, projection_dim=24))
    else:
        model = SiglipModel(SiglipConfig(text_config=text, vision_config=vision))
    model.eval()
    path = tmp_path / f"tiny-{family}"
    model.save_pretrained(path)
    tokenizer.save_pretrained(path)
    return path, model, tokenizer


def _frame(H=48, W=64, seed=0):
    rng = np.random.default_rng(seed)
    rgb = rng.integers(0, 255, (H, W, 3), dtype=np.uint8)
    depth = np.full((H, W), 1.5, np.float32)
    depth[:, W // 2 :] = 2.5  # a depth jump: two segments
    return Frame(rgb, depth, Intrinsics(60.0, 60.0, W / 2, H / 2), np.eye(4))


@pytest.mark.parametrize("family", ["clip", "siglip"])
def test_tiny_round_trip_crops_and_dense(tmp_path, family):
    path, ref_model, tokenizer = _save_tiny(tmp_path, family)
    frame = _frame()
    for mode in ("crops", "dense"):
        p = create_perception(family, model_path=str(path), mode=mode, dense_max_side=64,
                              segmenter_options=dict(min_area=0.01))
        D = 24 if family == "clip" else 32
        assert p.dim == D and p.space == f"{family}-tiny-{family}"
        out = p.process(frame)
        M = int(out.instance_ids.max()) + 1
        assert M == 2, "the depth jump splits the frame in two"
        f = out.instance_features
        assert f.shape == (M, D) and f.dtype == torch.float32
        assert torch.allclose(f.norm(dim=1), torch.ones(M), atol=1e-5)
        assert out.embedding_space == p.space
        assert set(p.last_timings) >= {"segment", "features"}
        assert not torch.allclose(f[0], f[1]), "different image content gives different features"

    # text tower: same numbers as the reference model's own feature function
    q = p.encode_text(["cat", "dog"])
    assert q.shape == (2, D) and torch.allclose(q.norm(dim=1), torch.ones(2), atol=1e-5)
    texts = ["a photo of a cat.", "a photo of a dog."]
    padding = True if family == "clip" else "max_length"
    tok = tokenizer(texts, padding=padding, truncation=True, max_length=16, return_tensors="pt")
    with torch.no_grad():
        if family == "clip":
            ref = ref_model.get_text_features(input_ids=tok["input_ids"], attention_mask=tok["attention_mask"])
        else:
            ref = ref_model.get_text_features(input_ids=tok["input_ids"])
    ref = getattr(ref, "pooler_output", ref)
    assert torch.allclose(q, torch.nn.functional.normalize(ref, dim=-1), atol=1e-5)


def test_tiny_clip_crop_matches_reference_image_features(tmp_path):
    """A crops-mode feature equals get_image_features on the same 32x32 crop."""
    path, ref_model, _ = _save_tiny(tmp_path, "clip")
    p = create_perception("clip", model_path=str(path), mode="crops", crop_margin=0.0)
    rgb = np.random.default_rng(1).integers(0, 255, (32, 32, 3), dtype=np.uint8)
    frame = Frame(rgb, np.ones((32, 32), np.float32), Intrinsics(30.0, 30.0, 16, 16), np.eye(4))
    ids = torch.zeros(32, 32, dtype=torch.int64)
    feat = p.extractor.extract(frame, ids)
    x = torch.from_numpy(rgb).permute(2, 0, 1)[None].float() / 255
    mean = torch.tensor([0.48145466, 0.4578275, 0.40821073]).reshape(1, 3, 1, 1)
    std = torch.tensor([0.26862954, 0.26130258, 0.27577711]).reshape(1, 3, 1, 1)
    with torch.no_grad():
        ref = ref_model.get_image_features(pixel_values=(x - mean) / std)
    ref = torch.nn.functional.normalize(getattr(ref, "pooler_output", ref), dim=-1)
    assert torch.allclose(feat, ref, atol=1e-4)


def test_missing_or_bad_model_path_fails_at_creation(tmp_path):
    missing = tmp_path / "nowhere"
    with pytest.raises(ConfigError, match="nowhere"):
        create_perception("clip", model_path=str(missing))
    with pytest.raises(ConfigError, match="model_path"):
        create_perception("siglip")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ConfigError, match="empty"):
        create_perception("clip", model_path=str(empty))
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "config.json").write_text("{not json")
    with pytest.raises(ConfigError, match="broken"):
        create_perception("clip", model_path=str(broken))
