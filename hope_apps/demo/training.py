"""Training: VertexFormer with configs/cpu_small.yaml and the demo's settings (configs/demo.yaml) on the
mixture of the converted stores, and Table 4 in miniature (the same data and steps with each input)."""
from __future__ import annotations

import math
from pathlib import Path

from hope_apps.demo.config import TRAIN_BASE, DemoConfig, DemoSize, load_config
from hope_apps.demo.evaluation import evaluate_pooled
from hope_apps.demo.stages import Timer, cli_run, device


def training_config(root: Path, mixture: Path, size: DemoSize, mano_dir: Path, config: DemoConfig, *,
                    use_rgb: bool, use_pose: bool, run: str) -> dict:
    """configs/cpu_small.yaml with the demo's model, data and train settings, as hope-train reads a config."""
    import yaml

    from hope_model.backbone import BACKBONES, STANDIN_ID

    raw = yaml.safe_load(TRAIN_BASE.read_text()) if TRAIN_BASE.is_file() else {}
    policy = config.model
    raw.setdefault("model", {}).update(dim=size.dim, use_rgb=use_rgb, use_pose=use_pose,
                                       pressure_gate_shift=math.log(config.train.contact_pos_weight),
                                       source_embedding=policy.source_embedding,
                                       motion_input=policy.motion_input and use_pose,
                                       contact_prior=policy.contact_prior)
    raw.setdefault("data", {}).update(stores=[], mixture=str(mixture), mano_dir=str(mano_dir), clip_len=size.clip_len,
                                      stride=size.stride, num_workers=0, shuffle_blocks=config.data.shuffle_blocks)
    if use_rgb:
        raw["model"]["patch_dim"] = BACKBONES[STANDIN_ID]["hidden_size"]
        raw["data"]["backbone_id"] = STANDIN_ID
    t = config.train
    raw.setdefault("train", {}).update(out=str(root / run), max_steps=size.steps, epochs=10_000, progress=False,
                                       batch_size=size.batch_size, device=device(), log_every=10,
                                       contact_pos_weight=t.contact_pos_weight, lr=t.lr, warmup_steps=t.warmup_steps,
                                       lr_schedule=t.lr_schedule, force_gradient=t.force_gradient)
    return raw


def train_model(root: Path, stores: list[str], size: DemoSize, mano_dir: Path, *, use_rgb: bool | None = None,
                use_pose: bool = True, run: str = "run", config: DemoConfig | None = None) -> dict:
    import torch
    import yaml

    from hope_model.config import config_from_dict
    from hope_model.train import train

    config = config or load_config()
    use_rgb = size.use_rgb if use_rgb is None else use_rgb
    torch.manual_seed(0)
    mixture = root / "mixture.json"
    cli_run(["mix", mixture] + sum((["--store", s] for s in stores), []))
    raw = training_config(root, mixture, size, mano_dir, config, use_rgb=use_rgb, use_pose=use_pose, run=run)
    cfg = config_from_dict(raw, where="demo config")
    (root / run).mkdir(parents=True, exist_ok=True)
    (root / run / "config.yaml").write_text(yaml.safe_dump(cfg.to_dict(), sort_keys=False))
    return train(cfg)


ABLATION_ROWS = (("MANO only", {"use_rgb": False}), ("image only", {"use_pose": False}), ("MANO + image", {}))


def run_ablation(root: Path, stores: list[str], size: DemoSize, mano_dir: Path, main: dict | None,
                 timer: Timer, config: DemoConfig | None = None) -> list[dict]:
    """Table 4 in miniature: the same data, steps and seed with each input; "MANO + image" is the
    demo's model itself. The image-only row keeps the global orientation and translation (as the
    paper's), and feeds the flat template instead of the posed vertices."""
    rows = []
    for name, inputs in ABLATION_ROWS:
        if not inputs and main is not None:
            rows.append({"input": name, **main})
            continue
        run = "ablation_" + name.replace(" ", "_").replace("+", "and")
        trained = timer.run(f"ablation: train {name}", train_model, root, stores, size, mano_dir, run=run,
                            use_rgb=inputs.get("use_rgb", size.use_rgb), use_pose=inputs.get("use_pose", True),
                            config=config)
        pooled = trained and timer.run(f"ablation: evaluate {name}", evaluate_pooled, trained["checkpoint"], stores,
                                       mano_dir)
        if pooled:
            rows.append({"input": name, "checkpoint": trained["checkpoint"], **pooled["pooled"]["vertexformer"]})
    return rows
