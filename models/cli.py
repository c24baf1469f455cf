"""Command groups of the vision core: ``atdn synth``, ``atdn eval ...``.

Each command is a thin shell over a library function that the tests call directly; heavy
imports happen inside the commands so that ``atdn --help`` stays instant.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

eval_app = typer.Typer(help="Evaluate trajectories.", no_args_is_help=True)
train_app = typer.Typer(help="Train the networks.", no_args_is_help=True)

DEFAULT_WEIGHTS = Path(__file__).resolve().parent / "weights"


def _csv(text: str) -> list[str]:
    return [t.strip() for t in text.split(",") if t.strip()]


def synth(
    out: Annotated[Path, typer.Option(help="Root of the KITTI-format output (sequences/, poses/).")],
    sequence: Annotated[str, typer.Option(help="Sequence name, e.g. 00.")] = "00",
    route: Annotated[
        Path | None, typer.Option(help="Drive exactly along this KITTI pose file instead of a procedural route.")
    ] = None,
    frames: Annotated[int | None, typer.Option(help="Number of frames (default: the whole route, or 600).")] = None,
    width: Annotated[int, typer.Option(help="Image width in pixels.")] = 416,
    height: Annotated[int, typer.Option(help="Image height in pixels.")] = 128,
    seed: Annotated[int, typer.Option(help="World seed: buildings, textures, procedural route.")] = 0,
    photometric: Annotated[
        bool, typer.Option(help="Per-sequence exposure changes, sensor noise and vignetting.")
    ] = False,
    photo_seed: Annotated[
        int | None, typer.Option(help="Seed of the photometric variation (default: the world seed).")
    ] = None,
    workers: Annotated[int, typer.Option(help="Render processes.")] = 2,
    vibration: Annotated[
        bool, typer.Option(help="Shake a procedural route's camera like KITTI's (pitch, roll, sway).")
    ] = False,
    condition: Annotated[
        str,
        typer.Option(
            help="Render the same world under: base, morning, evening, dusk, overcast, fog, rain, autumn, "
            "winter or traffic; or several joined by +, e.g. dusk+traffic."
        ),
    ] = "base",
    lateral_offset_m: Annotated[
        float,
        typer.Option(
            "--lateral-offset",
            help="Drive the route this many metres to the right (2.6: the lane beside; negative: left).",
        ),
    ] = 0.0,
    camera_yaw_deg: Annotated[float, typer.Option("--camera-yaw", help="Turn the camera right by DEG.")] = 0.0,
    camera_pitch_deg: Annotated[float, typer.Option("--camera-pitch", help="Tilt the camera up by DEG.")] = 0.0,
    mount_height_m: Annotated[
        float | None,
        typer.Option("--mount-height", help="Camera height above the road in metres (default: the route's, 1.65)."),
    ] = None,
    fov_deg: Annotated[
        float | None, typer.Option("--fov", help="Horizontal field of view in degrees (default: KITTI's, 81.6).")
    ] = None,
) -> None:
    """Render a synthetic street drive in the KITTI odometry layout."""
    from models.data.synth.generate import generate_sequence
    from models.data.synth.ground import CAMERA_HEIGHT_M

    seq_dir = generate_sequence(
        out,
        sequence,
        route=route,
        frames=frames,
        width=width,
        height=height,
        seed=seed,
        photometric=photometric,
        photo_seed=photo_seed,
        workers=workers,
        vibration=vibration,
        condition=condition,
        lateral_offset_m=lateral_offset_m,
        camera_yaw_deg=camera_yaw_deg,
        camera_pitch_deg=camera_pitch_deg,
        mount_height_m=CAMERA_HEIGHT_M if mount_height_m is None else mount_height_m,
        fov_deg=fov_deg,
    )
    typer.echo(f"wrote {seq_dir} and {out / 'poses' / (sequence + '.txt')}")


@eval_app.command("odometry")
def eval_odometry(
    gt: Annotated[Path, typer.Option(help="Ground-truth KITTI pose file.")],
    est: Annotated[Path, typer.Option(help="Estimated KITTI pose file (same frames).")],
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object.")] = False,
    plot: Annotated[
        Path | None,
        typer.Option(help="Write the paper's Fig. 3 (x, y, z over frames) and Fig. 4 (x-z path) to this PNG."),
    ] = None,
) -> None:
    """KITTI devkit odometry error (t_err %, r_err deg/m) and ATE RMSE after Umeyama alignment."""
    from models.data.kitti import read_kitti_poses
    from models.metrics import evaluate_odometry

    gt_poses, est_poses = read_kitti_poses(gt), read_kitti_poses(est)
    result = evaluate_odometry(gt_poses, est_poses)
    if plot is not None:
        from models.plots import plot_trajectory

        for written in plot_trajectory(gt_poses, est_poses, plot):
            typer.echo(f"wrote {written}", err=as_json)
    if as_json:
        typer.echo(json.dumps(result.as_dict()))
    else:
        typer.echo(result.summary())


@train_app.command("vo")
def train_vo_command(
    data: Annotated[Path, typer.Option(help="KITTI-format root.")],
    train: Annotated[str, typer.Option(help="Comma-separated training sequences, e.g. 01,02,03.")],
    val: Annotated[str, typer.Option(help="Held-out validation sequence.")],
    out: Annotated[Path, typer.Option(help="Where the best checkpoint goes.")] = DEFAULT_WEIGHTS / "vo.pt",
    epochs: Annotated[str, typer.Option(help="Epochs of the four stages (alpha 1, 0.7, 0.3, 0.3).")] = "5,5,10,10",
    windows: Annotated[str, typer.Option(help="Window lengths of the four stages.")] = "1,3,5,8",
    max_gap: Annotated[int, typer.Option(help="Frame gaps 1..G are trained on.")] = 3,
    samples_per_epoch: Annotated[int | None, typer.Option(help="Pairs per epoch (default: all g=1 pairs).")] = None,
    flow: Annotated[str, typer.Option(help="Flow estimator key, e.g. dis-medium or dis-fast.")] = "dis-medium",
    head: Annotated[str, typer.Option(help="regress, or motion_field (least-squares motion-field fit).")] = "regress",
    rot_weight: Annotated[float, typer.Option(help="Weight of the rotation error (radians) in the loss.")] = 1000.0,
    device: Annotated[str, typer.Option(help="cpu or cuda.")] = "cpu",
    seed: Annotated[int, typer.Option()] = 0,
    cache: Annotated[Path | None, typer.Option(help="Flow cache folder (default ROOT/flow_cache).")] = None,
) -> None:
    """Curriculum training of the VO regressor (CLVO stages, windowed composition loss)."""
    from models.errors import ConfigError
    from models.train.vo import PAPER_STAGES, Stage, VOTrainConfig, train_vo
    from models.vo import VOConfig

    ep, win = [int(e) for e in _csv(epochs)], [int(w) for w in _csv(windows)]
    if len(ep) != len(PAPER_STAGES) or len(win) != len(PAPER_STAGES):
        raise ConfigError(f"--epochs and --windows need {len(PAPER_STAGES)} values each")
    stages = tuple(Stage(s.alpha, w, e) for s, w, e in zip(PAPER_STAGES, win, ep, strict=True))
    conf = VOTrainConfig(stages=stages, max_gap=max_gap, samples_per_epoch=samples_per_epoch, device=device, seed=seed)
    result = train_vo(data, _csv(train), val, out, conf, VOConfig(flow=flow, head=head), cache_dir=cache)
    typer.echo(f"best {result.best} -> {result.checkpoint}")


def _register_training(app: typer.Typer) -> None:
    # these modules import torch at the top; the cost is paid by every atdn start (~2 s)
    from models.train.mapper import train_mapper_command
    from models.train.reloc_head import train_reloc_head_command

    app.command("mapper")(train_mapper_command)
    app.command("reloc-head")(train_reloc_head_command)


def register(cli: typer.Typer) -> None:
    """Mount this package's commands on the root ``atdn`` app."""
    _register_training(train_app)
    cli.command("synth")(synth)
    cli.add_typer(eval_app, name="eval")
    cli.add_typer(train_app, name="train")
