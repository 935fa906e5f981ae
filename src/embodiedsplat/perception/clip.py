"""CLIP-family backends (``transformers`` CLIPModel / SiglipModel) loaded from a local directory.

No CLIP weights can be downloaded here; users bring a saved model directory (``save_pretrained``
layout: ``config.json``, weights, tokenizer files, optionally ``preprocessor_config.json``).
Images are preprocessed in torch (resize + normalise; no torchvision, no image processor).

Modes:
- ``crops``: each instance's box crop at the model's image size, batched; the pooled, projected
  image embedding is the instance feature.
- ``dense`` (MaskCLIP, Zhou et al., ECCV 2022): one pass at a larger resolution (position
  embeddings interpolated); in the last block the attention output of each patch is replaced by
  its own value embedding (CLIP: ``out_proj(v_proj(ln1(x)))``, no residual, no MLP; SigLIP: the
  value path of the attention-pooling head followed by its MLP), then the final norm and
  projection give a per-patch embedding in the joint space, pooled over each instance mask.
"""

from __future__ import annotations

import json

import torch
import torch.nn.functional as F

from ..errors import ConfigError
from ..frame import Frame
from .base import check_texts, num_instances
from .pooling import cell_coverage, crop_boxes, instance_boxes, pool_cells, resize_to_multiple
from .text import check_model_dir, offline_env

__all__ = ["CLIPFamilyExtractor", "CLIPFamilyTextEncoder", "load_clip_family"]

_DEFAULT_NORM = {
    "clip": ((0.48145466, 0.4578275, 0.40821073), (0.26862954, 0.26130258, 0.27577711)),
    "siglip": ((0.5, 0.5, 0.5), (0.5, 0.5, 0.5)),
}


def _image_norm(path, family: str) -> tuple[tuple, tuple]:
    mean, std = _DEFAULT_NORM[family]
    cfg = path / "preprocessor_config.json"
    if cfg.is_file():
        try:
            data = json.loads(cfg.read_text())
        except (OSError, ValueError) as e:
            raise ConfigError("model_path", f"cannot read {str(cfg)!r}: {e}") from e
        mean = tuple(data.get("image_mean", mean))
        std = tuple(data.get("image_std", std))
    return mean, std


def load_clip_family(
    family: str,
    model_path,
    device: str = "cpu",
    mode: str = "crops",
    prompt_template: str = "a photo of a {}.",
    **options,
):
    """Load a CLIP (``family="clip"``) or SigLIP (``"siglip"``) model and tokenizer from a directory.

    Returns:
        (CLIPFamilyExtractor, CLIPFamilyTextEncoder) sharing the model.
    Raises:
        ConfigError: missing / unreadable directory or files (the path is named), wrong model type.
    """
    if family not in _DEFAULT_NORM:
        raise ConfigError("family", f"got {family!r}, expected 'clip' or 'siglip'")
    offline_env()
    path = check_model_dir(model_path, "model_path")
    from transformers import AutoTokenizer, CLIPModel, SiglipModel

    cls = CLIPModel if family == "clip" else SiglipModel
    try:
        model = cls.from_pretrained(str(path), local_files_only=True)
    except Exception as e:
        raise ConfigError("model_path", f"cannot load a {cls.__name__} from {str(path)!r}: {e}") from e
    try:
        tokenizer = AutoTokenizer.from_pretrained(str(path), local_files_only=True)
    except Exception as e:
        raise ConfigError("model_path", f"cannot load a tokenizer from {str(path)!r}: {e}") from e
    model = model.to(device).eval().requires_grad_(False)
    mean, std = _image_norm(path, family)
    space = f"{family}-{path.name}"
    ext = CLIPFamilyExtractor(model, family, mean, std, mode=mode, device=device, space=space, **options)
    text = CLIPFamilyTextEncoder(model, tokenizer, family, device=device, prompt_template=prompt_template)
    return ext, text


class CLIPFamilyExtractor:
    """Instance features from a CLIPModel / SiglipModel (see module docstring for the modes).

    Args:
        model: a loaded ``CLIPModel`` or ``SiglipModel`` (eval mode).
        family: ``"clip"`` or ``"siglip"``.
        mean, std: image normalisation.
        mode: ``"crops"`` or ``"dense"``.
        crop_margin, crop_batch: crops-mode context margin and batch size.
        dense_max_side: longer side of the dense-mode input (a multiple of the patch size).
    """

    def __init__(
        self, model, family: str, mean, std, mode: str = "crops", device: str = "cpu", space: str = "clip",
        crop_margin: float = 0.1, crop_batch: int = 32, dense_max_side: int = 448,
    ):
        if mode not in ("crops", "dense"):
            raise ConfigError("mode", f"got {mode!r}, expected 'crops' or 'dense'")
        vcfg = model.config.vision_config
        if dense_max_side < vcfg.patch_size or crop_batch < 1:
            raise ConfigError(
                "dense_max_side", f"got {dense_max_side} / crop_batch {crop_batch}, expected >= patch size / >= 1"
            )
        self.model, self.family, self.mode, self.space = model, family, mode, space
        self.device = torch.device(device)
        self.image_size = int(vcfg.image_size)
        self.patch = int(vcfg.patch_size)
        self.mean = torch.tensor(mean, dtype=torch.float32, device=self.device).reshape(1, 3, 1, 1)
        self.std = torch.tensor(std, dtype=torch.float32, device=self.device).reshape(1, 3, 1, 1)
        self.crop_margin, self.crop_batch, self.dense_max_side = float(crop_margin), int(crop_batch), int(dense_max_side)
        self.dim = int(model.config.projection_dim if family == "clip" else model.config.text_config.hidden_size)
        if family == "siglip":
            self.dim = int(getattr(model.config.text_config, "projection_size", None) or self.dim)

    def _normalize(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.mean) / self.std

    def image_embeddings(self, x: torch.Tensor) -> torch.Tensor:
        """[B, 3, s, s] RGB in [0, 1] at the model's image size -> [B, D] unit embeddings."""
        vm = self.model.vision_model
        out = vm(pixel_values=self._normalize(x), interpolate_pos_encoding=x.shape[-1] != self.image_size)
        emb = out.pooler_output
        if self.family == "clip":
            emb = self.model.visual_projection(emb)
        return F.normalize(emb.float(), dim=-1, eps=1e-12)

    def dense_patches(self, x: torch.Tensor) -> torch.Tensor:
        """MaskCLIP per-patch embeddings: [1, 3, h, w] (multiples of the patch) -> [h/p, w/p, D] unit."""
        vm = self.model.vision_model
        gh, gw = x.shape[-2] // self.patch, x.shape[-1] // self.patch
        out = vm(pixel_values=self._normalize(x), interpolate_pos_encoding=True, output_hidden_states=True)
        if self.family == "clip":
            h = out.hidden_states[-2]  # input of the last encoder block
            last = vm.encoder.layers[-1]
            v = last.self_attn.out_proj(last.self_attn.v_proj(last.layer_norm1(h)))
            emb = self.model.visual_projection(vm.post_layernorm(v))[:, 1:]  # drop CLS
        else:
            h = out.last_hidden_state  # already post-layernormed
            head = vm.head
            E = h.shape[-1]
            att = head.attention
            v = F.linear(h, att.in_proj_weight[2 * E:], att.in_proj_bias[2 * E:])
            o = att.out_proj(v)
            emb = o + head.mlp(head.layernorm(o))
        return F.normalize(emb[0].float(), dim=-1, eps=1e-12).reshape(gh, gw, -1)

    @torch.inference_mode()
    def extract(self, frame: Frame, instance_ids: torch.Tensor) -> torch.Tensor:
        """[H, W] int64 ids -> [M, D] float32 unit features (CPU)."""
        M = num_instances(instance_ids)
        if M == 0:
            return torch.zeros(0, self.dim)
        ids = instance_ids.to(self.device)
        img = frame.rgb.to(self.device).permute(2, 0, 1).float().div_(255.0)  # [3, H, W]
        if self.mode == "crops":
            boxes = instance_boxes(ids, M)
            out = [
                self.image_embeddings(crop_boxes(img, boxes[s : s + self.crop_batch], self.image_size,
                                                 self.crop_margin))
                for s in range(0, M, self.crop_batch)
            ]
            return torch.cat(out, 0).cpu()
        H, W = img.shape[-2:]
        h, w = resize_to_multiple(H, W, self.dense_max_side, self.patch)
        x = F.interpolate(img[None], size=(h, w), mode="bilinear", antialias=True, align_corners=False)
        cells = self.dense_patches(x)
        gh, gw, D = cells.shape
        return pool_cells(cell_coverage(ids, (gh, gw), M), cells.reshape(gh * gw, D)).cpu()


class CLIPFamilyTextEncoder:
    """Texts -> [Q, D] unit embeddings from the model's text tower.

    Args:
        prompt_template: ``str.format`` template, e.g. ``"a photo of a {}."``.
    """

    def __init__(self, model, tokenizer, family: str, device: str = "cpu", prompt_template: str = "a photo of a {}."):
        if "{}" not in prompt_template:
            raise ConfigError("prompt_template", f"got {prompt_template!r}, expected a template containing '{{}}'")
        self.model, self.tokenizer, self.family = model, tokenizer, family
        self.device = torch.device(device)
        self.prompt_template = prompt_template
        self.max_length = int(model.config.text_config.max_position_embeddings)
        if family == "clip":
            self.dim = int(model.config.projection_dim)
        else:
            tc = model.config.text_config
            self.dim = int(getattr(tc, "projection_size", None) or tc.hidden_size)

    @torch.inference_mode()
    def encode(self, texts: list[str]) -> torch.Tensor:
        texts = [self.prompt_template.format(t) for t in check_texts(texts)]
        if not texts:
            return torch.zeros(0, self.dim)
        # SigLIP pools the last position and was trained on max-length padding
        padding = True if self.family == "clip" else "max_length"
        tok = self.tokenizer(texts, padding=padding, truncation=True, max_length=self.max_length, return_tensors="pt")
        tm = self.model.text_model
        if self.family == "clip":
            out = tm(input_ids=tok["input_ids"].to(self.device), attention_mask=tok["attention_mask"].to(self.device))
            emb = self.model.text_projection(out.pooler_output)
        else:
            emb = tm(input_ids=tok["input_ids"].to(self.device)).pooler_output
        return F.normalize(emb.float(), dim=-1, eps=1e-12).cpu()
