"""``make weights``: the bundled default weights, reproduced from scratch on a 2-core CPU.

1. Render the training drives: procedural routes (straights, curves, junction turns, loops),
   each with its own world seed, KITTI-like camera vibration and photometric variation on;
   and one more procedural drive to pick the best VO epoch on.
2. Train the VO net with the CLVO curriculum (``models.train.vo``).
3. Train the mapping encoder on the keyframes of the training drives (``models.train.mapper``).
4. Measure the held-out figures on the KITTI-00 route rendered with its own world seed — a
   route and a world the weights never saw — and write ``manifest.json`` beside the weights.

Nothing rendered along the KITTI-00 route is ever trained on or used to choose an epoch.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import subprocess
import sys
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from models.errors import ConfigError

REPO = Path(__file__).resolve().parents[2]
HELDOUT_WORLD_SEED = 2000
HELDOUT_SEQUENCE = "00"


@dataclass(frozen=True)
class Recipe:
    train_seeds: tuple[int, ...] = (101, 102, 103, 104, 105, 106, 107, 108)
    train_frames: int = 1200
    val_seed: int = 109
    val_frames: int = 900
    width: int = 416
    height: int = 128
    vo_epochs: tuple[int, int, int, int] = (8, 3, 3, 3)
    vo_windows: tuple[int, int, int, int] = (1, 2, 3, 4)
    vo_samples_per_epoch: int = 19_200
    vo_channels: tuple[int, ...] = (32, 64, 128, 192, 256)
    vo_hidden: int = 512
    # 3 were enough for one condition; across conditions the validation recall still rose at 3
    mapper_epochs: int = 10
    # each drive is also rendered under this many of MAPPER_VARIANTS (the next ones in turn,
    # drive by drive), for the mapper's cross-condition training (issue 11 §3)
    variants_per_drive: int = 4
    # and every drive also under these, whatever its turn: another vehicle's camera, drawn per
    # drive (until 24 December only 3 of the 8 training drives had one, and the other vehicle's
    # recall fell to 0.51 as the lanes and the light rose)
    every_drive_variants: tuple[str, ...] = ("rig",)
    # the share of the mapper's inputs turned and zoomed as another camera would see them
    # (models.train.mapper.ViewAugment): every vehicle's mounting differs
    mapper_view_prob: float = 0.25
    # ... their focal lengths scaled by a log-uniform factor in this range (below 1: a wider
    # view, with a margin the original did not see), and what fills that margin
    mapper_view_focal: tuple[float, float] = (0.87, 1.15)
    mapper_view_padding: str = "reflection"
    # what the mapper's encoder sees (MapperConfig.input_norm): the image and its local
    # contrast. Against the image alone: evening 0.36 -> 0.79, fog 0.72 -> 0.95, winter 0.77 ->
    # 0.90, the revisit held, dusk 0.44 -> 0.21. The local contrast alone lost the geometry
    # (another vehicle 0.20) and the revisit (BENCHMARKS §12a)
    mapper_input_norm: str = "both"
    # its local contrast taken of the log image, floored at 0.1 (MapperConfig.contrast_domain):
    # a dark frame keeps its detail (dusk fell 0.44 -> 0.21 with "both" in the linear domain)
    mapper_contrast_domain: str = "log"
    mapper_contrast_floor: float = 0.1
    seed: int = 0

    @classmethod
    def quick(cls) -> Recipe:
        """A smoke-test recipe: minutes, not an hour; its weights are not the bundled ones."""
        return cls(
            train_seeds=(101, 102),
            train_frames=120,
            val_frames=120,
            vo_epochs=(1, 1, 0, 0),
            vo_samples_per_epoch=256,
            vo_channels=(8, 16, 16, 32, 32),
            vo_hidden=32,
            mapper_epochs=1,
            variants_per_drive=1,
            every_drive_variants=(),
        )


def seq_name(seed: int) -> str:
    return f"{seed:02d}"


def git_revision() -> str:
    try:
        rev = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True, check=True)
        dirty = subprocess.run(["git", "status", "--porcelain"], cwd=REPO, capture_output=True, text=True, check=True)
        return rev.stdout.strip() + ("-dirty" if dirty.stdout.strip() else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


# the other renders of a training drive the mapper learns to see as the same places: the
# named conditions of models.data.synth.conditions, another lane, and another vehicle's camera
# (drawn per drive, so that no one rig is learned; the held-out benchmark's rig is not among
# them by construction, bench.reloc_conditions)
MAPPER_VARIANTS = ("dusk", "fog", "rain", "winter", "traffic", "evening", "autumn", "overcast", "lanes", "rig")


def variant_options(variant: str, seed: int) -> dict[str, Any]:
    """The ``generate_sequence`` options of one of :data:`MAPPER_VARIANTS` for the drive of ``seed``."""
    if variant == "lanes":
        # another lane 1.5-3 m over, drawn per drive like the rig, to the right of odd seeds'
        # drives and the left of even ones, so that both sides are seen (until 23 December, a
        # fixed 2.6 m to the right: "lane")
        rng = np.random.default_rng([seed, 7002])
        return {"lateral_offset_m": float((1.0 if seed % 2 else -1.0) * rng.uniform(1.5, 3.0))}
    if variant == "rig":
        rng = np.random.default_rng([seed, 7001])
        return {
            "camera_yaw_deg": float(rng.uniform(-6, 6)),
            "camera_pitch_deg": float(rng.uniform(-3, 3)),
            "mount_height_m": float(rng.uniform(1.3, 2.1)),
            "fov_deg": float(rng.uniform(70, 100)),
        }
    if variant in MAPPER_VARIANTS:
        return {"condition": variant}
    raise ConfigError(f"unknown mapper variant {variant!r}; choose one of {', '.join(MAPPER_VARIANTS)}")


def drive_variants(recipe: Recipe) -> dict[str, list[str]]:
    """Each drive's variant sequence names (``<drive>_<variant>``), training drives then validation."""
    seeds = [*recipe.train_seeds, recipe.val_seed]
    k, n = recipe.variants_per_drive, len(MAPPER_VARIANTS)
    unknown = set(recipe.every_drive_variants) - set(MAPPER_VARIANTS)
    if unknown:
        raise ConfigError(f"unknown mapper variants {sorted(unknown)}; choose from {', '.join(MAPPER_VARIANTS)}")
    out = {}
    for i, seed in enumerate(seeds):
        turn = [MAPPER_VARIANTS[(i * k + j) % n] for j in range(min(k, n))]
        names = turn + [v for v in recipe.every_drive_variants if v not in turn]
        out[seq_name(seed)] = [f"{seq_name(seed)}_{v}" for v in names]
    return out


def render_training_data(recipe: Recipe, root: Path) -> list[str]:
    """Render (or reuse) the training and validation drives and their variants; returns the
    training sequence names."""
    from models.data.synth.generate import generate_sequence

    variants = drive_variants(recipe)
    for seed, frames in [*((s, recipe.train_frames) for s in recipe.train_seeds), (recipe.val_seed, recipe.val_frames)]:
        for name in [seq_name(seed), *variants[seq_name(seed)]]:
            if (root / "poses" / f"{name}.txt").exists():
                continue  # a complete drive: the pose file is written last
            options = variant_options(name.split("_", 1)[1], seed) if "_" in name else {}
            generate_sequence(
                root,
                name,
                frames=frames,
                width=recipe.width,
                height=recipe.height,
                seed=seed,
                photometric=True,
                # the photometric seed differs per render: a variant is another day, not this one
                photo_seed=seed if not options else zlib.crc32(name.encode()) % 100_000,
                vibration=True,
                **options,
            )
    return [seq_name(s) for s in recipe.train_seeds]


def render_heldout(shared: Path, root: Path, width: int = 416, height: int = 128, photo_seed: int | None = None) -> str:
    """The KITTI-00 route rendered with its own world seed: the held-out test drive."""
    from models.data.synth.generate import generate_sequence

    route = shared / "data" / "kitti00" / "KITTI_00_gt.txt"
    name = HELDOUT_SEQUENCE if photo_seed is None else f"{HELDOUT_SEQUENCE}r{photo_seed}"
    if not (root / "poses" / f"{name}.txt").exists():
        generate_sequence(
            root,
            name,
            route=route,
            width=width,
            height=height,
            seed=HELDOUT_WORLD_SEED,
            photometric=True,
            photo_seed=photo_seed,
        )
    return name


def evaluate_vo(weights: Path, root: Path, sequence: str) -> dict[str, Any]:
    """t_err, r_err and ATE of every VO mode on one sequence."""
    from models.data.kitti import KittiSequence
    from models.metrics import evaluate_odometry
    from models.train.vo import load_grey_images
    from models.vo import VO_MODES, VisualOdometry

    seq = KittiSequence.open(root, sequence)
    out: dict[str, Any] = {}
    images: np.ndarray | None = None
    for mode in VO_MODES:
        vo = VisualOdometry.from_checkpoint(weights, mode=mode)
        if images is None:
            images = load_grey_images(seq, vo.image_size)
        t0 = time.perf_counter()
        traj = vo.run(images, seq.intrinsics.scaled(*vo.image_size), times=seq.times)
        r = evaluate_odometry(seq.require_poses(), traj)
        out[mode] = {
            **r.as_dict(),
            "segments": r.segments,
            "frames": r.frames,
            "ms_per_frame": round((time.perf_counter() - t0) / max(len(seq) - 1, 1) * 1000, 2),
            "geometric_share": vo.stats.geometric / max(vo.stats.pairs, 1),
        }
    return out


@dataclass
class Timings:
    seconds: dict[str, float] = field(default_factory=dict)

    def run(self, name: str, fn: Any, *args: Any, **kwargs: Any) -> Any:
        t0 = time.perf_counter()
        try:
            return fn(*args, **kwargs)
        finally:
            self.seconds[name] = round(time.perf_counter() - t0, 1)
            print(f"[make weights] {name}: {self.seconds[name]} s", file=sys.stderr, flush=True)


def build_weights(
    recipe: Recipe,
    shared: Path,
    work: Path,
    out: Path,
    heldout: bool = True,
    reuse_vo: bool = False,
    reuse_mapper: bool = False,
) -> Path:
    """Run the whole recipe; returns the manifest path.

    ``reuse_vo`` keeps an existing ``out/vo.pt`` (trained by this recipe: its own metadata
    says how) instead of training it again, and records so in the manifest; ``reuse_mapper``
    the same for ``out/mapper.pt``. The training seconds of a reused stage are carried over
    from the manifest already there.
    """
    earlier: dict[str, Any] = {}
    if (out / "manifest.json").is_file():
        earlier = json.loads((out / "manifest.json").read_text()).get("seconds", {})
    from models.mapper import MapperConfig, read_mapper_checkpoint
    from models.train.mapper import MapperTrainConfig, ViewAugment, train_mapper
    from models.train.vo import Stage, VOTrainConfig, train_vo
    from models.vo import VOConfig, load_vo_checkpoint, weights_version

    t = Timings()
    data = work / "data"
    out.mkdir(parents=True, exist_ok=True)
    train = t.run("render training drives", render_training_data, recipe, data)
    val = seq_name(recipe.val_seed)
    alphas = (1.0, 0.7, 0.3, 0.3)
    stages = tuple(Stage(a, w, e) for a, w, e in zip(alphas, recipe.vo_windows, recipe.vo_epochs, strict=True) if e > 0)
    vo_conf = VOTrainConfig(stages=stages, samples_per_epoch=recipe.vo_samples_per_epoch, seed=recipe.seed)
    net_conf = VOConfig(
        image_width=recipe.width, image_height=recipe.height, channels=recipe.vo_channels, hidden=recipe.vo_hidden
    )
    if reuse_vo:
        _, meta = load_vo_checkpoint(out / "vo.pt")
        vo_best, vo_source = meta.get("val"), "reused: trained earlier by this recipe (see its train_config)"
    else:
        vo_result = t.run(
            "train VO", train_vo, data, train, val, out / "vo.pt", vo_conf, net_conf, cache_dir=work / "flow_cache"
        )
        vo_best, vo_source = vo_result.best, "trained in this run"
    mapper_conf = MapperTrainConfig(
        model=MapperConfig(
            input_norm=recipe.mapper_input_norm,
            contrast_domain=recipe.mapper_contrast_domain,
            contrast_floor=recipe.mapper_contrast_floor,
        ),
        epochs=recipe.mapper_epochs,
        view=ViewAugment(
            prob=recipe.mapper_view_prob, focal_scale=recipe.mapper_view_focal, padding=recipe.mapper_view_padding
        ),
        val_sequences=(val,),
        seed=recipe.seed,
    )
    if reuse_mapper:
        mapper_source = "reused: trained earlier by this recipe (see its train_config)"
    else:
        t.run(
            "train mapper", train_mapper, mapper_conf, data, train, out / "mapper.pt", variants=drive_variants(recipe)
        )
        mapper_source = "trained in this run"
    for stage, reused, log in (
        ("train VO", reuse_vo, "vo.log.jsonl"),
        ("train mapper", reuse_mapper, "mapper.log.jsonl"),
    ):
        if reused and stage in earlier:
            t.seconds[stage] = earlier[stage]
        elif reused and (out / log).is_file():  # no earlier manifest: the training log's own clock
            lines = (out / log).read_text().splitlines()
            if lines:
                t.seconds[stage] = float(json.loads(lines[-1]).get("elapsed_s", 0.0))

    figures: dict[str, Any] = {}
    if heldout:
        name = t.run(
            "render held-out KITTI-00 route", render_heldout, shared, work / "heldout", recipe.width, recipe.height
        )
        figures["vo"] = t.run("evaluate VO on the held-out route", evaluate_vo, out / "vo.pt", work / "heldout", name)

    vo_model, vo_meta = load_vo_checkpoint(out / "vo.pt")
    mapper = read_mapper_checkpoint(out / "mapper.pt")
    manifest = {
        "command": "make weights",
        "python": f"{sys.executable} -m models.train.default_weights " + " ".join(sys.argv[1:]),
        "git_revision": git_revision(),
        "machine": f"{platform.machine()}, {platform.system()}, torch CPU",
        "recipe": dataclasses.asdict(recipe),
        "data": {
            "renderer": "atdn synth (models.data.synth), photometric variation and camera vibration on",
            "train": dict.fromkeys(train, recipe.train_frames),
            "val": {val: recipe.val_frames},
            "variants": drive_variants(recipe),
            "heldout": "KITTI-00 ground-truth route (../shared/data/kitti00/KITTI_00_gt.txt), "
            f"world seed {HELDOUT_WORLD_SEED}, never trained on",
        },
        "vo": {
            "file": "vo.pt",
            "version": weights_version(vo_model),
            "val": vo_best,
            "source": vo_source,
            "config": dataclasses.asdict(vo_model.config),
            "train_frames": vo_meta.get("training_data", {}).get("train_frames"),
        },
        "mapper": {
            "file": "mapper.pt",
            "version": mapper.version,
            "val": mapper.metadata.get("val"),
            "source": mapper_source,
        },
        "heldout_figures": figures,
        "seconds": t.seconds,
        "total_seconds": round(sum(t.seconds.values()), 1),
    }
    path = out / "manifest.json"
    path.write_text(json.dumps(manifest, indent=2, default=str) + "\n")
    return path


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--shared", type=Path, default=REPO.parent / "shared", help="the shared folder (../shared)")
    parser.add_argument("--work", type=Path, default=REPO / "runs" / "weights", help="rendered data and caches")
    parser.add_argument("--out", type=Path, default=REPO / "models" / "weights", help="where the weights go")
    parser.add_argument("--quick", action="store_true", help="a minutes-long smoke run (not the bundled weights)")
    parser.add_argument("--reuse-vo", action="store_true", help="keep the existing vo.pt; train the mapper only")
    parser.add_argument("--reuse-mapper", action="store_true", help="keep the existing mapper.pt")
    parser.add_argument("--no-heldout", action="store_true", help="skip the held-out KITTI-00 evaluation")
    args = parser.parse_args(argv)
    recipe = Recipe.quick() if args.quick else Recipe()
    if not args.no_heldout and not (args.shared / "data" / "kitti00" / "KITTI_00_gt.txt").is_file():
        parser.error(f"{args.shared}/data/kitti00/KITTI_00_gt.txt not found (pass --shared, or --no-heldout)")
    for flag, name in ((args.reuse_vo, "vo.pt"), (args.reuse_mapper, "mapper.pt")):
        if flag and not (args.out / name).is_file():
            parser.error(f"--reuse-{name[:-3]}: {args.out / name} not found")
    manifest = build_weights(
        recipe,
        args.shared,
        args.work,
        args.out,
        heldout=not args.no_heldout,
        reuse_vo=args.reuse_vo,
        reuse_mapper=args.reuse_mapper,
    )
    print(manifest.read_text())


if __name__ == "__main__":
    main()
