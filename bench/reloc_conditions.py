"""The hard relocalization benchmark (issue 11 §2): a map of the base drive, queries from a
world that changed.

    python -m bench.reloc_conditions [--weights DIR] [--stride N] [--variants a,b,...]

The map is the held-out KITTI-00 route rendered in its base condition (``render_heldout``):
its keyframes chosen on the ground truth every 1.5 m / 5 degrees, with their true poses, so
this measures place recognition, not VO drift. Every variant drives the same route through the
same world (seed 2000), with another exposure and noise seed, under one change: each named
condition of ``models.data.synth.conditions`` (light, weather, season, traffic), another lane,
and another vehicle's camera (yaw, pitch, mounting height and field of view). Every ``stride``-th
frame of a variant is a query. The encoder sees each query through the map's camera
(``models.views.to_camera`` with its drive's calibration), as the service does with a query
sent with its intrinsics and with every upload; ``--no-intrinsics`` measures without. A lens
narrower than the map's is matched as the service matches it: in its own view of the map, each
keyframe cropped to what the lens sees (``models.views.narrower_view``, the service's
``app.services.lens_views``), the query as taken; the row's ``encoder_encoder_camera`` is the
same query through the map's camera, as before 24 December (a thirteenth session). Another
vehicle's queries are sent with its camera's mounting rotation (yaw and pitch) and seen turned
back to look straight ahead (``--no-mount``: without, as before a fourteenth session).
``--estimate-mount N`` declares no turn: every drive's turn, the map's and each variant's, is
read from the service's VO over N of its frames (``models.mount``), as a session that
declares none has it estimated: the map's over its first N, each variant's over N from the
middle of the route, another stretch of road. The map's keyframes and the queries are turned
back by their own drive's estimate. The
baselines are scored on the frames as taken, and where a variant's camera differs from the
map's, on the resampled frames too (``thumbnails_resampled``, ``hog_resampled``): which suits
them better depends on the camera (BENCHMARKS §12d).

Reported per variant, for the mapping encoder, the 32x10 grey thumbnails and HOG
(``models.baselines``): recall@1 and recall@5 within 5 m and 10 m of the query's true camera
position. For the encoder, the Fig. 6 outlier test as the service runs it (``relocalize_loose``
without the VO step): the share of wrong answers (the best keyframe farther than 10 m) that it
flags, and the share of right ones (within 5 m) that it flags wrongly.

``--answers`` also scores the service's whole answer against the truth: the loose method with
its refinement (``models.loops.pair_motion`` on the service's flow, the query's camera, the
road under the keyframe's), query by query in two settings: ``now``, the service's (the places
of a flagged or unrefined match checked by their geometry, ``LooseRelocConfig.verify_places``,
and the pair's images equalized, ``LoopConfig.equalize``), and ``before`` (the best match
alone, its images as taken). For each: the answer's position error (median, p90, and the share
within 1, 5 and 10 m), how it was refined, how many places were measured, whether the answer
is the embedding's best, the time of the search and refinement, and the outlier flags of wrong
and right answers.

The renders are cached beside the held-out ones (``--work``): about a minute each here.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from bench._common import REPO, command_line, heldout_arguments, machine, set_threads, write_json
from bench.reloc import recall


@dataclass(frozen=True)
class Variant:
    """One query drive: a label and the ``generate_sequence`` options that make it."""

    label: str
    options: dict[str, Any] = field(default_factory=dict)

    @property
    def folder_name(self) -> str:
        return "c_" + "".join(ch if ch.isalnum() else "_" for ch in self.label)


CONDITION_VARIANTS = ["morning", "evening", "dusk", "overcast", "fog", "rain", "autumn", "winter", "traffic"]
VARIANTS = [
    Variant("revisit (exposure and noise only)"),
    *(Variant(c, {"condition": c}) for c in CONDITION_VARIANTS),
    Variant("other lane (2.6 m left)", {"lateral_offset_m": -2.6}),
    # KITTI's camera: 1.65 m up, 81 degrees wide; another vehicle's differs in every respect
    Variant(
        "other vehicle (yaw 4, pitch -3 deg, 1.95 m up, fov 95)",
        {"camera_yaw_deg": 4.0, "camera_pitch_deg": -3.0, "mount_height_m": 1.95, "fov_deg": 95.0},
    ),
    # two more, outside every range the training rigs are drawn from (fov 70-100 degrees,
    # 1.3-2.1 m up, yaw within 6 and pitch within 3 degrees): a wide lens on a low car and a
    # narrow one on a van (added 24 December)
    Variant(
        "wide vehicle (yaw -3, pitch 2 deg, 1.2 m up, fov 115)",
        {"camera_yaw_deg": -3.0, "camera_pitch_deg": 2.0, "mount_height_m": 1.2, "fov_deg": 115.0},
    ),
    Variant(
        "narrow vehicle (yaw 2, pitch -1 deg, 2.3 m up, fov 60)",
        {"camera_yaw_deg": 2.0, "camera_pitch_deg": -1.0, "mount_height_m": 2.3, "fov_deg": 60.0},
    ),
]
QUERY_PHOTO_SEED = 3001  # every variant's exposure and noise: not the map's, not bench.reloc's


def render_variant(shared: Path, root: Path, variant: Variant) -> str:
    """Render (once) the held-out route as ``variant`` into ``root``; returns its sequence name."""
    from models.data.synth.generate import generate_sequence
    from models.train.default_weights import HELDOUT_WORLD_SEED

    name = variant.folder_name
    if not (root / "poses" / f"{name}.txt").exists():
        generate_sequence(
            root,
            name,
            route=shared / "data" / "kitti00" / "KITTI_00_gt.txt",
            seed=HELDOUT_WORLD_SEED,
            photometric=True,
            photo_seed=QUERY_PHOTO_SEED,
            **variant.options,
        )
    return name


def estimated_turn(seq: Any, weights: Path, frames: int, start: int = 0) -> dict[str, float | int]:
    """A drive's camera turn as the service estimates it for a session that declares none: its
    VO (the service's defaults) over ``frames`` frames of the drive from ``start``, then
    ``models.mount``."""
    import tempfile

    from app.services.container import build_pipeline
    from bench._common import service_settings
    from models.data.kitti import load_image
    from models.mount import heading_of_motion, mount_from_heading

    with tempfile.TemporaryDirectory() as tmp:
        vo = build_pipeline(service_settings(Path(tmp), weights=weights, database_url=None)).vo
        stop = min(start + frames, len(seq))
        # only the frames it reads, not the whole route's 4541
        images = np.stack([load_image(p, vo.image_size, grey=True) for p in seq.image_paths[start:stop]])
        times = np.asarray(seq.times, dtype=np.float64)[start:stop]
        t0 = time.perf_counter()
        traj = vo.run(images, seq.intrinsics.scaled(*vo.image_size), times=times)
        vo_s = time.perf_counter() - t0
    heading = heading_of_motion(traj)
    if heading is None:
        return {"yaw_deg": 0.0, "pitch_deg": 0.0, "pairs": 0, "start": start, "frames": stop - start}
    yaw, pitch = mount_from_heading(heading)
    return {
        "yaw_deg": round(yaw, 3),
        "pitch_deg": round(pitch, 3),
        "pairs": heading.pairs,
        "start": start,
        "frames": stop - start,
        "vo_s": round(vo_s, 1),
    }


def load_frames(seq: Any, frames: np.ndarray) -> np.ndarray:
    from models.data.kitti import load_image
    from models.mapper import SERVICE_IMAGE_SIZE

    return np.stack([load_image(seq.image_paths[int(i)], SERVICE_IMAGE_SIZE) for i in frames])


def descriptors(images: np.ndarray, encoder: Any, camera: Any = None, mount: Any = None) -> dict[str, np.ndarray]:
    """Each method's descriptors of RGB frames. ``camera`` (the frames' intrinsics) and ``mount``
    (how their camera is turned on its car) are for the encoder, which sees them through the
    map's camera, looking straight ahead, as the service does; the baselines get the frames as
    taken (``main`` scores them on the resampled frames as well)."""
    from models.baselines import hog_descriptors, thumbnail_descriptors
    from models.mapper import embed_images

    def encode(batch: np.ndarray) -> np.ndarray:
        return embed_images(encoder, batch, camera=camera, mount=mount)

    return {
        "encoder": np.concatenate([encode(images[s : s + 256]) for s in range(0, len(images), 256)]),
        "thumbnails": thumbnail_descriptors(images),
        "hog": hog_descriptors(images),
    }


def outlier_rates(keyframes: Any, index: Any, q_emb: np.ndarray, q_pos: np.ndarray) -> dict[str, float | int | None]:
    """The outlier test on each query's best match: flags among wrong answers and among right ones."""
    from models.reloc import relocalize_loose

    flagged, error = [], []
    for e, p in zip(q_emb, q_pos, strict=True):
        r = relocalize_loose(keyframes, query_embedding=e, index=index)
        flagged.append(r.is_outlier)
        error.append(float(np.linalg.norm(r.pose[:3, 3] - p)))
    f, err = np.array(flagged), np.array(error)
    wrong, right = err > 10.0, err <= 5.0
    return {
        "wrong_answers": int(wrong.sum()),
        "wrong_flagged": None if not wrong.any() else float(f[wrong].mean()),
        "right_flagged": None if not right.any() else float(f[right].mean()),
    }


def answer_errors(
    keyframes: Any,
    index: Any,
    q_emb: np.ndarray,
    q_images: np.ndarray,
    q_poses: np.ndarray,
    kf_intrinsics: Any,
    q_intrinsics: Any,
    camera_height_m: float,
) -> dict[str, Any]:
    """The service's loose answers, refined, with and without the places checked by their
    geometry, query by query (see the module docstring)."""
    import dataclasses

    from models.flow import flow_from_key
    from models.loops import RELOC_PAIR_CONFIG, pair_motion
    from models.reloc import LooseRelocConfig, relocalize_loose

    flow = flow_from_key("dis-fine")  # the service's VO flow
    settings = {
        "now": (LooseRelocConfig(), RELOC_PAIR_CONFIG),
        # before 24 December (a sixteenth session): the best match alone, its images as taken
        "before": (LooseRelocConfig(verify_places=0), dataclasses.replace(RELOC_PAIR_CONFIG, equalize=False)),
    }
    found: dict[str, dict[str, list[Any]]] = {
        name: {"error": [], "method": [], "places": [], "moved": [], "flagged": [], "ms": []} for name in settings
    }
    for e, image, T in zip(q_emb, q_images, q_poses, strict=True):
        for name, (conf, pair_conf) in settings.items():

            def motion(
                kf_id: int, a: np.ndarray, b: np.ndarray, *, equalized: bool = False, pair_conf: Any = pair_conf
            ) -> Any:
                return pair_motion(
                    flow, a, b, kf_intrinsics, camera_height_m, q_intrinsics, pair_conf, equalized=equalized
                )

            t0 = time.perf_counter()
            r = relocalize_loose(
                keyframes, query_embedding=e, query_image=image, index=index, pair_motion_fn=motion, conf=conf
            )
            f = found[name]
            f["ms"].append((time.perf_counter() - t0) * 1000)
            f["error"].append(float(np.linalg.norm(r.pose[:3, 3] - T[:3, 3])))
            f["method"].append(r.method)
            f["places"].append(r.places_verified)
            f["moved"].append(r.keyframe_id != r.candidates[0][0])
            f["flagged"].append(r.is_outlier)
    out: dict[str, Any] = {}
    for name, f in found.items():
        err, flagged = np.array(f["error"]), np.array(f["flagged"])
        wrong, right = err > 10.0, err <= 5.0
        methods, counts = np.unique(f["method"], return_counts=True)
        out[name] = {
            "median_m": round(float(np.median(err)), 3),
            "p90_m": round(float(np.percentile(err, 90)), 3),
            **{f"within_{r:g}m": round(float((err <= r).mean()), 3) for r in (1.0, 5.0, 10.0)},
            "methods": {str(m): int(c) for m, c in zip(methods, counts, strict=True)},
            "places_mean": round(float(np.mean(f["places"])), 3),
            "moved": int(np.sum(f["moved"])),
            "ms_p50": round(float(np.median(f["ms"])), 2),
            "ms_mean": round(float(np.mean(f["ms"])), 2),
            "wrong_answers": int(wrong.sum()),
            "wrong_flagged": None if not wrong.any() else round(float(flagged[wrong].mean()), 3),
            "right_flagged": None if not right.any() else round(float(flagged[right].mean()), 3),
        }
    return out


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    heldout_arguments(parser)
    parser.add_argument("--stride", type=int, default=3, help="query every N-th frame of each variant")
    parser.add_argument("--variants", default=None, help="comma-separated labels' first words (default: all)")
    parser.add_argument(
        "--no-intrinsics",
        action="store_true",
        help="take every query as from the map's camera, as a client that sends no intrinsics (before 24 December)",
    )
    parser.add_argument(
        "--no-lens-views",
        action="store_true",
        help="match a narrower lens through the map's camera too, as before the lens views (24 December)",
    )
    parser.add_argument(
        "--no-mount",
        action="store_true",
        help="send no mounting rotation with another vehicle's queries, as before 24 December (a fourteenth session)",
    )
    parser.add_argument(
        "--estimate-mount",
        type=int,
        default=0,
        metavar="N",
        help="declare no turn: estimate every drive's (the map's too) from VO over its first N frames, as the "
        "service does for a session that declares none",
    )
    parser.add_argument(
        "--answers",
        action="store_true",
        help="score the service's refined answers too, with and without the places checked by their geometry",
    )
    parser.add_argument("--json", type=Path, default=REPO / "runs" / "bench" / "reloc_conditions.json")
    args = parser.parse_args(argv)
    set_threads(2)

    from models.baselines import hog_descriptors, thumbnail_descriptors
    from models.data.kitti import KittiSequence
    from models.keyframes import select_keyframes
    from models.mapper import SERVICE_IMAGE_SIZE, embed_images, load_mapper
    from models.reloc import BruteForceIndex, KeyframeSet
    from models.train.default_weights import render_heldout
    from models.views import CANONICAL_CAMERA, is_canonical, mount_rotation, narrower_view, to_camera

    chosen = VARIANTS
    if args.variants:
        wanted = {w.strip() for w in args.variants.split(",")}
        chosen = [v for v in VARIANTS if v.label.split()[0] in wanted]
    base = KittiSequence.open(args.work, render_heldout(args.shared, args.work))
    poses = base.require_poses()
    kf = select_keyframes(poses)
    kf_pos = poses[kf, :3, 3]
    encoder = load_mapper(args.weights / "mapper.pt")
    t0 = time.perf_counter()
    map_images = load_frames(base, kf)
    map_turn = None
    if args.estimate_mount:
        map_turn = estimated_turn(base, args.weights, args.estimate_mount)
        print(f"map drive's turn, estimated: {map_turn}", flush=True)
    map_mount = None if map_turn is None else mount_rotation(map_turn["yaw_deg"], map_turn["pitch_deg"])
    map_desc = descriptors(map_images, encoder, base.intrinsics.scaled(*SERVICE_IMAGE_SIZE), map_mount)
    print(f"map: {len(kf)} keyframes of the base drive ({time.perf_counter() - t0:.0f} s)", flush=True)
    indexes = {name: BruteForceIndex(d) for name, d in map_desc.items()}
    if map_mount is not None:
        # the baselines' resampled queries are turned back by their estimate: so is their map
        turned_map = to_camera(map_images, CANONICAL_CAMERA, mount=map_mount)
        indexes["thumbnails_resampled"] = BruteForceIndex(thumbnail_descriptors(turned_map))
        indexes["hog_resampled"] = BruteForceIndex(hog_descriptors(turned_map))
    keyframes = KeyframeSet(
        poses=poses[kf],
        ids=np.arange(len(kf)),
        embeddings=map_desc["encoder"],
        images=map_images if args.answers else None,
    )

    results: dict[str, Any] = {}
    for variant in chosen:
        t0 = time.perf_counter()
        seq = KittiSequence.open(args.work, render_variant(args.shared, args.work, variant))
        t_render = time.perf_counter() - t0
        q = np.arange(0, len(seq), args.stride)
        q_pos = seq.require_poses()[q, :3, 3]
        # the encoder as the service runs it on a query sent with its camera's intrinsics
        camera = None if args.no_intrinsics else seq.intrinsics.scaled(*SERVICE_IMAGE_SIZE)
        q_images = load_frames(seq, q)
        # the mounting rotation a vehicle declares with its camera
        o = variant.options
        turn = None
        if camera is None or args.no_mount:
            mount = None
        elif args.estimate_mount:
            # from another stretch of road than the map's, as another vehicle's drive would be
            turn = estimated_turn(seq, args.weights, args.estimate_mount, start=len(seq) // 2)
            mount = mount_rotation(turn["yaw_deg"], turn["pitch_deg"])
        else:
            mount = mount_rotation(float(o.get("camera_yaw_deg", 0.0)), float(o.get("camera_pitch_deg", 0.0)))
        q_desc = descriptors(q_images, encoder, camera, mount)
        view = None if camera is None or args.no_lens_views else narrower_view(camera)
        view_index, view_indexes, view_build_s = indexes["encoder"], {}, 0.0
        if view is not None and camera is not None:
            # as the service: the map's keyframes seen through the lens, and the query as taken
            t_view = time.perf_counter()
            in_view = np.concatenate(
                [embed_images(encoder, map_images[s : s + 256], view=view) for s in range(0, len(kf), 256)]
            )
            view_build_s = time.perf_counter() - t_view
            view_index = BruteForceIndex(in_view)
            q_desc["encoder_encoder_camera"] = q_desc["encoder"]
            q_desc["encoder"] = embed_images(encoder, q_images, camera=camera, view=view)
            # the baselines given the same view, for a fair comparison: the map's keyframes
            # cropped to the lens, the queries as taken
            cropped = to_camera(map_images, CANONICAL_CAMERA, view)
            view_indexes = {
                "thumbnails_view": BruteForceIndex(thumbnail_descriptors(cropped)),
                "hog_view": BruteForceIndex(hog_descriptors(cropped)),
            }
            q_desc["thumbnails_view"] = thumbnail_descriptors(to_camera(q_images, camera, view))
            q_desc["hog_view"] = hog_descriptors(to_camera(q_images, camera, view))
        if camera is not None and (not is_canonical(camera) or map_mount is not None):
            # the baselines given the encoder's input too, where it differs: each keeps its better
            resampled = to_camera(q_images, camera, mount=mount)
            q_desc["thumbnails_resampled"] = thumbnail_descriptors(resampled)
            q_desc["hog_resampled"] = hog_descriptors(resampled)
        dist = np.linalg.norm(q_pos[:, None] - kf_pos[None], axis=2)
        row: dict[str, Any] = {"queries": len(q), "render_s": round(t_render, 1)}
        if turn is not None:
            row["estimated_turn"] = turn
        for name, d in q_desc.items():
            if view is not None and name == "encoder":
                index = view_index
            elif name.endswith("_view"):
                index = view_indexes[name]
            elif name in indexes:
                index = indexes[name]
            else:
                index = indexes[name.removesuffix("_resampled").removesuffix("_encoder_camera")]
            _, ranked = index.search(d, 5)
            row[name] = {
                f"recall@{k}_{r:g}m": round(recall(dist, ranked, k, r), 3) for k in (1, 5) for r in (5.0, 10.0)
            }
        if view is not None:
            row["lens_view"] = {"camera": view.as_dict(), "build_s": round(view_build_s, 1), "keyframes": len(kf)}
        row["outlier_test"] = outlier_rates(
            keyframes, view_index if view is not None else indexes["encoder"], q_desc["encoder"], q_pos
        )
        results[variant.label] = row
        e, t, h = (row[n]["recall@1_5m"] for n in ("encoder", "thumbnails", "hog"))
        o = row["outlier_test"]
        also = ""
        if "hog_resampled" in row:
            rt, rh = (row[f"{n}_resampled"]["recall@1_5m"] for n in ("thumbnails", "hog"))
            also = f" (resampled {rt:.3f}, {rh:.3f})"
        if "encoder_encoder_camera" in row:
            also += f" (encoder through the map's camera {row['encoder_encoder_camera']['recall@1_5m']:.3f}"
            also += f"; in the view: thumbnails {row['thumbnails_view']['recall@1_5m']:.3f}"
            also += f", hog {row['hog_view']['recall@1_5m']:.3f})"
        print(
            f"{variant.label:55s} R@1 5m: encoder {e:.3f}  thumbnails {t:.3f}  hog {h:.3f}{also}  "
            f"flags: wrong {o['wrong_flagged']} of {o['wrong_answers']}, right {o['right_flagged']}",
            flush=True,
        )
        if args.answers:
            t_answers = time.perf_counter()
            row["answers"] = answer_errors(
                keyframes,
                view_index if view is not None else indexes["encoder"],
                q_desc["encoder"],
                q_images,
                seq.require_poses()[q],
                base.intrinsics.scaled(*SERVICE_IMAGE_SIZE),
                seq.intrinsics.scaled(*SERVICE_IMAGE_SIZE),
                1.65,  # the map's (KITTI's) camera height: the road is fitted under the keyframe's camera
            )
            a, b = row["answers"]["now"], row["answers"]["before"]
            print(
                f"   answers within 5 m: now {a['within_5m']:.3f} (median {a['median_m']:.2f} m, "
                f"{a['places_mean']:.2f} places, {a['moved']} moved, {a['ms_mean']:.1f} ms), before "
                f"{b['within_5m']:.3f} (median {b['median_m']:.2f} m, {b['ms_mean']:.1f} ms) "
                f"({time.perf_counter() - t_answers:.0f} s)",
                flush=True,
            )
    write_json(
        args.json,
        {
            "command": command_line("bench.reloc_conditions", argv),
            "machine": machine(),
            "map_keyframes": len(kf),
            "query_photo_seed": QUERY_PHOTO_SEED,
            "query_intrinsics": not args.no_intrinsics,
            "lens_views": not args.no_lens_views,
            "map_estimated_turn": map_turn,
            "results": results,
        },
    )
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
