"""Training: pretrain the public base, retrain a private network, the learned face mask; eval-recon."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Any

import typer

from toolkit.choices import ModelPreset, RetrainPreset
from toolkit.cli.common import (
    BaseOpt,
    DenoiseOpt,
    app,
    config_options,
    load_model,
    parse_denoise,
    parse_split,
    shipped_base,
)
from toolkit.train.config import RetrainConfig


@app.command()
def pretrain(
    out: Annotated[Path, typer.Option("--out", help="Run directory (model.safetensors, logs).")],
    preset: Annotated[ModelPreset, typer.Option(help="Network size and recipe.")] = ModelPreset.SMALL,
    steps: Annotated[int | None, typer.Option(min=1, help="Training steps.")] = None,
    minutes: Annotated[float | None, typer.Option(help="Stop after this many minutes.")] = None,
    seed: Annotated[int | None, typer.Option(help="Random seed.")] = None,
    device: Annotated[str, typer.Option(help="cpu | cuda")] = "cpu",
    resume: Annotated[bool, typer.Option("--resume", help="Continue the run in --out.")] = False,
    init: Annotated[Path | None, typer.Option(
        "--init", help="Start from this base's weights (same preset) instead of random ones.")] = None,
    low_light_share: Annotated[float | None, typer.Option(
        "--low-light-share", min=0.0, max=1.0,
        help="Share of training sequences seen by the low-light DVS (default 0).")] = None,
    lr: Annotated[float | None, typer.Option(
        "--lr", min=0.0, help="Peak learning rate; the cosine decays to a tenth of it.")] = None,
) -> None:
    """Train the public base network on simulated sequences (E2VID's recipe)."""
    from toolkit.train.pretrain import pretrain as run
    from toolkit.train.pretrain import pretrain_config

    cfg = pretrain_config(preset.value, steps=steps, minutes=minutes, seed=seed, device=device,
                          init=str(init) if init is not None else None,
                          low_light_share=low_light_share, lr=lr,
                          lr_min=lr / 10 if lr is not None else None)
    path = run(out, cfg, resume=resume)
    typer.echo(f"wrote {path}")


@app.command("eval-recon")
def eval_recon_cmd(
    scene: Annotated[Path, typer.Argument(help="Scene directory (ECD layout with frames).")],
    model: BaseOpt = None,
    json_out: Annotated[Path | None, typer.Option("--json", help="Write the results as JSON.")] = None,
    max_blocks: Annotated[int | None, typer.Option("--max-blocks", min=1)] = None,
    unsafe_load: Annotated[bool, typer.Option("--unsafe-load", help="Allow full unpickling.")] = False,
) -> None:
    """Reconstruction quality (MAE, SSIM) of a model and two classical baselines."""
    from toolkit.eval.recon import eval_recon

    net = load_model(shipped_base(model), None, unsafe_load)[0]
    res = eval_recon(scene, net, max_blocks=max_blocks)
    if json_out is not None:
        json_out.write_text(json.dumps(res, indent=2))
    from rich.console import Console
    from rich.table import Table

    t = Table(title=f"{scene}: {res['blocks']} blocks (affine-matched / raw)")
    for c in ("method", "MAE", "SSIM", "MAE raw", "SSIM raw"):
        t.add_column(c)
    for name in ("network", "direct_integration", "leaky_integration"):
        if name in res:
            r = res[name]
            t.add_row(name, f"{r['mae']:.4f}", f"{r['ssim']:.4f}", f"{r['mae_raw']:.4f}",
                      f"{r['ssim_raw']:.4f}")
    Console(width=120).print(t)


@app.command()
@config_options(RetrainConfig)
def retrain(
    scene: Annotated[Path, typer.Option("--scene", help="Scene directory or event file of the room.")],
    out: Annotated[Path, typer.Option("--out", help="Run directory.")],
    base: Annotated[Path | None, typer.Option(
        "--base", help="Public base checkpoint Θ (default: the shipped base, models/base-small.safetensors).")
                    ] = None,
    preset: Annotated[RetrainPreset, typer.Option(help="Recipe.")] = RetrainPreset.QUICK,
    split: Annotated[str | None, typer.Option(help="k,j (default 2,2).")] = None,
    no_adv: Annotated[bool, typer.Option("--no-adv", help="Ablation: no adversarial loss.")] = False,
    no_watermark: Annotated[bool, typer.Option("--no-watermark", help="Ablation: no watermark.")] = False,
    resume: Annotated[bool, typer.Option("--resume", help="Continue the run in --out.")] = False,
    config: Annotated[Path | None, typer.Option(
        "--config", help="Settings from a YAML file (RetrainConfig's field names) or another run's "
                         "config.yaml (its whole recipe); the options given here override them.")
                      ] = None,
    denoise_ms: DenoiseOpt = None,
    unsafe_load: Annotated[bool, typer.Option("--unsafe-load", help="Allow full unpickling.")] = False,
    **settings: Any,
) -> None:
    """Per-room private re-training with the adversarial loss and the noise watermark."""
    from toolkit.train.config import read_retrain_settings, retrain_config
    from toolkit.train.retrain import retrain as run

    cfg = retrain_config(preset.value, read_retrain_settings(config) if config else None,
                         split=parse_split(split) if split else None, adv=False if no_adv else None,
                         watermark=False if no_watermark else None,
                         denoise_us=parse_denoise(denoise_ms), **settings)
    path = run(scene, shipped_base(base), out, cfg, resume=resume, allow_unsafe=unsafe_load)
    typer.echo(f"wrote {path} (watermark: {out / 'watermark.npy'}, keep it on the device)")


face_mask_app = typer.Typer(help="The sensor filter's learned face mask.", no_args_is_help=True)


app.add_typer(face_mask_app, name="face-mask")


@face_mask_app.command("train")
def face_mask_train_cmd(
    scenes: Annotated[list[Path], typer.Argument(
        help="Training scenes: people scenes (with face masks) and others (negatives).")],
    out: Annotated[Path, typer.Option("--out", help="ONNX file to write (and OUT.json).")],
    val: Annotated[list[Path] | None, typer.Option(help="Held-out scenes to score (repeatable).")
                   ] = None,
    steps: Annotated[int, typer.Option(min=1)] = 1500,
    seed: Annotated[int, typer.Option()] = 0,
) -> None:
    """Train the face mask on simulated scenes and export it for the device (onnxruntime)."""
    from toolkit.train.face_mask import train_face_mask

    rep = train_face_mask(scenes, out, steps=steps, seed=seed, val=val or [])
    for k, v in rep.items():
        if isinstance(v, dict):
            typer.echo(f"{k}: face pixels covered {v['face_cover']:.2f}, background {v['bg_cover']:.3f}, "
                       f"IoU {v['iou']:.2f}")
    typer.echo(f"wrote {out} ({rep['parameters']} parameters, {rep['minutes']} min)")
