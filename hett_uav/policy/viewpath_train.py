"""Training the view path (`policy.viewpath`) on near-target walks, and measuring its heading.

    report = train_view_path(ViewPathTrainConfig(out="runs/viewpath.safetensors"))   # the whole phase
    data = render_walks(world, tasks, n_walks, rng, config)          # rendered, labelled walk states
    losses = train_steps(net, opt, data, instructions, n, batch, gen, label_sigma_cells=1.0)
    errs = heading_errors_deg(net, heldout, instructions)            # per-state |turn error|, degrees

Walks are `train.near_target_walk` (states like the fine stage's); each state's label is the target's
heatmap cell and the turn to face it. `train_view_path` is the phase `hett-uav train-viewpath` runs and
`scripts/probe_fine_heading.py --encoder viewpath` probes with: its vocabulary is built from the train_seen
instructions as HETT's trainer builds its own, so `hett-uav train --view-path-init` accepts the file.
"""

from __future__ import annotations

import hashlib
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from hett_uav.citynav.geo import wrap_pi
from hett_uav.policy.train import near_target_walk
from hett_uav.policy.viewpath import (
    ViewPath,
    ViewPathConfig,
    ViewPathError,
    heading_of,
    rotate90,
    target_cell,
    view_input,
)

FAR_M = 8.0  # rows also give the error at states this far from the target (nearer ones succeed whatever the heading)
HELDOUT_SPLITS = ("val_seen", "val_unseen", "test_unseen")


@dataclass
class WalkViews:
    """Rendered walk states: views (V, S, S, 4) float16, task index, label turn (rad), cell,
    distance (m)."""

    views: np.ndarray
    task: np.ndarray
    turn_rad: np.ndarray
    cell: np.ndarray
    dist_m: np.ndarray
    rule_err_deg: np.ndarray | None = None  # (V,) the rule's heading error per state, when rendered with rule


#: the per-state arrays every WalkViews has (rule_err_deg only when rendered with the rule)
WALK_FIELDS = ("views", "task", "turn_rad", "cell", "dist_m")


def render_walks(
    world,
    tasks,
    n_walks: int,
    rng: np.random.Generator,
    config: ViewPathConfig,
    states: int = 8,
    pick_random: bool = True,
    rule: bool = False,
) -> WalkViews:
    """n_walks near-target walks (`train.near_target_walk`) over `tasks`, every state rendered and
    labelled with the turn to face the target and its heatmap cell. pick_random False: walk k uses
    tasks[k]. rule True: also the training-free rule's heading error at each state (`rule_heading_rad`)."""
    views, task_ids, turns, cells, dists, rule_errs = [], [], [], [], [], []
    for k in range(n_walks):
        ti = int(rng.integers(len(tasks))) if pick_random else k % len(tasks)
        t = tasks[ti]
        r = world.renderer(t.map_name)
        tx, ty = t.target_xy
        for x, y, z, yaw in near_target_walk(t, rng, n_states=states):
            obs = r.render(x, y, z, yaw)
            half = max(z - t.ground_level_m, 1.0)
            views.append(view_input(obs.rgb, obs.depth_m, half, config.image_px))
            turn = wrap_pi(math.atan2(ty - y, tx - x) - yaw)
            dist = math.hypot(tx - x, ty - y)
            turns.append(turn)
            cells.append(
                target_cell(dist * math.cos(turn), dist * math.sin(turn), half, config.grid)
            )
            task_ids.append(ti)
            dists.append(dist)
            if rule:
                pred = rule_heading_rad(t.instruction, obs, half)
                err = 90.0 if pred is None else abs(math.degrees(wrap_pi(pred - turn)))
                rule_errs.append(err)
    return WalkViews(
        np.stack(views),
        np.asarray(task_ids),
        np.asarray(turns, np.float32),
        np.asarray(cells, np.int64),
        np.asarray(dists, np.float32),
        np.asarray(rule_errs, np.float32) if rule else None,
    )


def rule_heading_rad(instruction: str, observation, alt_agl_m: float, prior_sigma_m: float = 25.0) -> float | None:
    """The training-free rule's turn (rad, CCW +) at one view: to the colour + height blob it would fly to
    (`rule.detect`, `rule.pick_blob` with its 25 m prior), None when it finds none or the text has no cue
    (the probe counts those as 90 degrees, a random heading's mean error)."""
    from hett_uav.policy.rule import detect, parse_target, pick_blob

    score = detect(observation.rgb, observation.depth_m, alt_agl_m, parse_target(instruction))
    blob = pick_blob(score, alt_agl_m, prior_sigma_m)
    return None if blob is None else math.atan2(blob[1], blob[0])


def _batch_tokens(
    net: ViewPath, instructions: Sequence[str], task_ids: np.ndarray
) -> dict[str, torch.Tensor]:
    return net.tokenize([instructions[int(i)] for i in task_ids])


def heading_errors_deg(
    net: ViewPath, data: WalkViews, instructions: Sequence[str], batch: int = 128
) -> np.ndarray:
    """Per-state |turn error| (degrees) of the heatmap's heading against the bearing to the
    target."""
    was = net.training
    net.eval()
    out = []
    with torch.no_grad():
        for lo in range(0, len(data.views), batch):
            v = torch.from_numpy(data.views[lo : lo + batch]).permute(0, 3, 1, 2)
            logits = net(v, _batch_tokens(net, instructions, data.task[lo : lo + batch]))
            e = heading_of(logits, net.config.grid) - torch.from_numpy(
                data.turn_rad[lo : lo + batch]
            )
            out.append(torch.rad2deg(torch.atan2(torch.sin(e), torch.cos(e)).abs()).numpy())
    net.train(was)
    return np.concatenate(out)


def soft_targets(cells: torch.Tensor, grid: int, sigma_cells: float) -> torch.Tensor:
    """(B, G*G) label distributions: a Gaussian of sigma_cells around each target cell (one-hot at 0)."""
    if sigma_cells <= 0:
        return F.one_hot(cells, grid * grid).float()
    r, c = (cells // grid).float()[:, None], (cells % grid).float()[:, None]
    idx = torch.arange(grid * grid)
    rr, cc = (idx // grid).float()[None], (idx % grid).float()[None]
    w = torch.exp(-0.5 * ((rr - r) ** 2 + (cc - c) ** 2) / sigma_cells**2)
    return w / w.sum(1, keepdim=True)


def mirror(view: torch.Tensor, cells: torch.Tensor, grid: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Mirror views (B, C, S, S) left-right and their target cells with them (-1 stays -1)."""
    r, c = cells // grid, cells % grid
    return torch.flip(view, dims=(3,)), torch.where(cells >= 0, r * grid + (grid - 1 - c), cells)


def train_steps(
    net: ViewPath,
    opt: torch.optim.Optimizer,
    data: WalkViews,
    instructions: Sequence[str],
    n_steps: int,
    batch: int,
    gen: torch.Generator,
    label_sigma_cells: float = 0.0,
    schedule=None,
    flip: bool = False,
) -> list[float]:
    """n_steps of cross-entropy on the target's cell (states whose target is out of view are
    skipped), each batch rotated by a random multiple of 90 degrees. label_sigma_cells > 0 spreads
    the label over the neighbouring cells (a Gaussian); `schedule` (an LR scheduler) steps after each step;
    flip True mirrors each batch left-right with probability 1/2 (the labels with it)."""
    net.train()
    g = net.config.grid
    losses = []
    cells_all = torch.from_numpy(data.cell)
    valid = torch.nonzero(cells_all >= 0).flatten()
    for _ in range(n_steps):
        idx = valid[torch.randint(0, len(valid), (batch,), generator=gen)]
        v = torch.from_numpy(data.views[idx.numpy()]).permute(0, 3, 1, 2).float()
        v, cells = rotate90(v, cells_all[idx], int(torch.randint(0, 4, (1,), generator=gen)), g)
        if flip and bool(torch.randint(0, 2, (1,), generator=gen)):
            v, cells = mirror(v, cells, g)
        logits = net(v, _batch_tokens(net, instructions, data.task[idx.numpy()]))
        target = soft_targets(cells, g, label_sigma_cells)
        loss = -(target * F.log_softmax(logits, -1)).sum(-1).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        if schedule is not None:
            schedule.step()
        losses.append(float(loss.detach()))
    return losses


def elapsed(t0: float) -> str:
    return f"{time.perf_counter() - t0:.0f} s"


@dataclass
class ViewPathTrainConfig:
    """One view path training phase. The defaults are the shipped default's first phase (the view path
    `hett-uav train --view-path-init` then loads)."""

    data: str | None = None  # data root; None = the built-in synthetic city
    # more data roots (e.g. `hett-uav data synth --seed 7`) whose train_seen maps add training walks: more maps,
    # not more walks (`walks` stays the total); the vocabulary and the held-out walks stay `data`'s
    extra_data: tuple[str, ...] = ()
    refined: bool = True  # walk to the refined annotations' targets (False: the original, noisy ones)
    out: str = "runs/viewpath.safetensors"  # the checkpoint (+ .json report beside it); "" writes nothing
    walks: int = 3000  # near-target walks of train_seen (8 states each)
    steps: int = 600  # AdamW steps
    rounds: int = 3  # held-out reports (and checkpoints, with save_every_round) during training
    heldout: int = 150  # episodes per held-out split, one walk each
    batch: int = 32  # views per step
    lr: float = 3e-3
    seed: int = 0
    threads: int = 0  # torch CPU threads (0 = torch's default); the weights' last bits depend on it
    cue_channels: bool = True  # the parsed colour cue's per-pixel similarity and height bands as inputs
    channels: int = 16  # conv channels
    label_sigma: float = 1.0  # the target cell's label spread over its neighbours (Gaussian sigma, cells; 0 one-hot)
    one_cycle: bool = True  # one-cycle learning rate (10 % warm-up, cosine decay to the end of `steps`)
    flip: bool = True  # mirror half the training batches left-right
    rule: bool = False  # also the training-free rule's heading error on the same held-out walks
    rule_only: bool = False  # render the held-out walks and report the rule only; train and write nothing
    save_every_round: bool = False  # write the checkpoint after every round, not only at the end
    write_report: bool = True  # the JSON report beside `out` (the probe writes its own --json instead)

    def __post_init__(self) -> None:
        counts = {"walks": self.walks, "steps": self.steps, "rounds": self.rounds, "heldout": self.heldout,
                  "batch": self.batch, "channels": self.channels}
        bad = [f"{k} {v}" for k, v in counts.items() if not (isinstance(v, int) and v >= 1)]
        if bad:
            raise ViewPathError(f"walks, steps, rounds, heldout, batch and channels must be positive: {', '.join(bad)}")
        if self.rounds > self.steps:
            raise ViewPathError(f"rounds ({self.rounds}) cannot exceed steps ({self.steps})")
        if not (self.lr > 0 and math.isfinite(self.lr)):
            raise ViewPathError(f"lr must be a positive number, got {self.lr}")
        if not (self.label_sigma >= 0 and math.isfinite(self.label_sigma)):
            raise ViewPathError(f"label_sigma must be >= 0, got {self.label_sigma}")
        if self.threads < 0:
            raise ViewPathError(f"threads must be >= 0, got {self.threads}")
        self.extra_data = tuple(str(p) for p in self.extra_data)
        if self.out and Path(self.out).suffix != ".safetensors":
            raise ViewPathError(f"the view path file {self.out} must end in .safetensors")


def check_writable(path: str | Path) -> Path:
    """`io.check_writable` with a ViewPathError (the view path's commands report their errors as theirs)."""
    from hett_uav.io import check_writable as check

    return check(path, ViewPathError)


def clustered_se(values: np.ndarray, clusters: np.ndarray) -> float:
    """The standard error of values.mean() when the values come in correlated clusters (the states of one
    walk): the cluster-robust variance sum_c (sum_{i in c} (v_i - mean))^2 / n^2, times C / (C - 1).
    NaN with fewer than two clusters."""
    labels, inv = np.unique(clusters, return_inverse=True)
    if len(labels) < 2:
        return float("nan")
    resid = np.bincount(inv, weights=values - values.mean(), minlength=len(labels))
    var = (resid**2).sum() / len(values) ** 2 * len(labels) / (len(labels) - 1)
    return float(math.sqrt(var))


def error_row(name: str, errs: np.ndarray, dists: np.ndarray, walks: np.ndarray | None = None) -> dict:
    """{name_deg: mean error, name_far_deg: mean error at states >= FAR_M from the target}; with `walks`
    (each state's walk) also their standard errors name_se_deg, name_far_se_deg (`clustered_se`: a walk's
    states are not independent draws)."""
    far = dists >= FAR_M
    row = {f"{name}_deg": float(errs.mean()), f"{name}_far_deg": float(errs[far].mean())}
    if walks is not None:
        row[f"{name}_se_deg"] = clustered_se(errs, walks)
        row[f"{name}_far_se_deg"] = clustered_se(errs[far], walks[far])
    return row


def error_text(row: dict) -> str:
    """A row's heading errors: `train 40.1 (>= 8 m: 38.0), val_unseen 45.9 +- 1.1 (>= 8 m: 43.0 +- 1.2), ...`."""
    def fmt(key: str) -> str:
        se = row.get(key[: -len("_deg")] + "_se_deg")
        return f"{row.get(key, float('nan')):5.1f}" + ("" if se is None else f" +- {se:.1f}")

    names = [k[: -len("_deg")] for k in row if k.endswith("_deg") and not k.endswith(("_far_deg", "_se_deg"))]
    return ", ".join(f"{n} {fmt(n + '_deg')} (>= {FAR_M:.0f} m: {fmt(n + '_far_deg')})" for n in names)


def round_line(row: dict) -> str:
    """One round's heading errors, one line: `step N: heading error (deg) train 40.1 (>= 8 m: 38.0), ...`."""
    loss = f" (loss {row['loss']:.4f})" if "loss" in row else ""
    steps = "    ?" if row["steps"] is None else f"{row['steps']:5d}"
    return f"step {steps}: heading error (deg) " + error_text(row) + loss


def _print(line: str) -> None:
    print(line, flush=True)


def _heldout_walks(bench, cfg: ViewPathTrainConfig, vcfg: ViewPathConfig, say) -> tuple[dict, dict]:
    """The held-out walks every report reads (`cfg.heldout` seeded episodes of each held-out split, one
    walk each) and the report they start, with the rule's errors on them when `cfg.rule`."""
    from hett_uav.citynav.tasks import select

    sets = {}
    for split in HELDOUT_SPLITS:
        tasks = select(bench.tasks(split), cfg.heldout, seed=cfg.seed)
        if not tasks:
            raise ViewPathError(f"the data root has no {split} episodes to report on")
        sets[split] = (render_walks(bench, tasks, len(tasks), np.random.default_rng(cfg.seed + 1), vcfg,
                                    pick_random=False, rule=cfg.rule or cfg.rule_only),
                       [t.instruction for t in tasks])
    report = {"args": asdict(cfg), "rounds": [], "rule": {},
              "views": {k: len(d.views) for k, (d, _) in sets.items()}}
    if cfg.rule or cfg.rule_only:
        for k, (d, _) in sets.items():
            report["rule"].update(error_row(k, d.rule_err_deg, d.dist_m, d.task))
        say("rule (colour + height, no training) on the same walks: heading error (deg) " + error_text(report["rule"]))
    return sets, report


def _train_tasks(cfg: ViewPathTrainConfig, bench):
    """The benchmark (`bench`, else `cfg.data`'s with `cfg.refined`) and its train_seen tasks, which the
    training walks and the vocabulary come from."""
    if bench is None:
        from hett_uav.citynav.cache import ensure_data
        from hett_uav.citynav.tasks import Benchmark

        bench = Benchmark(ensure_data(cfg.data), refined=cfg.refined)
    train_tasks = bench.tasks("train_seen")
    if not train_tasks:
        raise ViewPathError("the data root has no train_seen episodes to walk near")
    return bench, train_tasks


def _extra_sources(cfg: ViewPathTrainConfig, bench) -> list:
    """(Benchmark, train_seen tasks) of each `cfg.extra_data` root, less its maps whose RGB raster is byte for
    byte one of `bench`'s unseen maps (the held-out walks must stay on unseen maps; a map of the same name in
    another synthetic city is another map). A root with no train_seen map left, or `bench`'s own root, is
    refused."""
    from hett_uav.citynav.layout import DataRoot
    from hett_uav.citynav.tasks import Benchmark

    def digest(root: Path, name: str) -> str:
        return hashlib.sha256(DataRoot(root).rgb_path(name).read_bytes()).hexdigest()

    if not cfg.extra_data:
        return []
    if bench.root is None:
        raise ViewPathError("--train-data needs the --data benchmark on disk (its unseen maps are compared)")
    main_root = Path(bench.root)
    unseen = {digest(main_root, m) for m in {t.map_name for s in ("val_unseen", "test_unseen") for t in bench.tasks(s)}}
    out = []
    for root in cfg.extra_data:
        extra = Benchmark(Path(root), refined=cfg.refined)
        if Path(extra.root).resolve() == main_root.resolve():
            raise ViewPathError(f"--train-data {root} is the --data root itself")
        tasks = extra.tasks("train_seen")
        same = sorted(m for m in {t.map_name for t in tasks} if digest(extra.root, m) in unseen)
        tasks = [t for t in tasks if t.map_name not in same]
        if not tasks:
            raise ViewPathError(f"--train-data {root} has no train_seen map that is not one of --data's unseen maps"
                                + (f" (the same rasters: {', '.join(same)})" if same else ""))
        out.append((extra, tasks))
    return out


def _training_walks(sources: list, cfg: ViewPathTrainConfig, vcfg: ViewPathConfig) -> tuple[WalkViews, list, dict]:
    """`cfg.walks` training walks over the sources' tasks (each source's share in proportion to its tasks,
    the first source's walks first), their instructions (indexed by `WalkViews.task`) and the maps walked,
    by root. With one source this is `render_walks(bench, tasks, cfg.walks, rng(seed))` exactly."""
    rng = np.random.default_rng(cfg.seed)
    total = sum(len(tasks) for _, tasks in sources)
    parts, instr, maps = [], [], {}
    left = cfg.walks
    for k, (world, tasks) in enumerate(sources):
        n = left if k == len(sources) - 1 else min(left, round(cfg.walks * len(tasks) / total))
        left -= n
        if n:
            w = render_walks(world, tasks, n, rng, vcfg)
            w.task = w.task + len(instr)
            parts.append(w)
        if k > 0:
            world.release_maps()  # an extra root's maps are not walked again (many maps, much memory)
        instr.extend(t.instruction for t in tasks)
        maps[str(world.root or "built-in")] = sorted({t.map_name for t in tasks})
    if len(parts) == 1:
        return parts[0], instr, maps
    walks = WalkViews(*(np.concatenate([getattr(p, f) for p in parts]) for f in WALK_FIELDS))
    return walks, instr, maps


def _round_row(net: ViewPath, steps: int | None, train_sub: WalkViews, instr: Sequence[str], sets: dict) -> dict:
    """One report round: the heading errors on the training subset and on every held-out split."""
    row = {"steps": steps, **error_row("train", heading_errors_deg(net, train_sub, instr), train_sub.dist_m)}
    for k, (d, ins) in sets.items():
        row.update(error_row(k, heading_errors_deg(net, d, ins), d.dist_m, d.task))
    return row


def evaluate_view_path(path: str | Path, cfg: ViewPathTrainConfig, bench=None,
                       log: Callable[[str], None] | None = _print) -> dict:
    """A trained view path's heading error on the held-out walks `train_view_path` reports on (the same
    seeded walks for the same `cfg.seed` and `cfg.heldout`), and on the first `cfg.heldout` of its
    training walks; trains and writes nothing. Returns a report in `train_view_path`'s form with one round
    (its `steps` from the file's metadata where it has them, else None)."""
    from hett_uav.policy.checkpoint import load_trained_view_path
    from hett_uav.policy.viewpath import view_macs

    say = log or (lambda line: None)
    if cfg.threads > 0:
        torch.set_num_threads(cfg.threads)
    t0 = time.perf_counter()
    net = load_trained_view_path(path)
    bench, train_tasks = _train_tasks(cfg, bench)
    instr = [t.instruction for t in train_tasks]
    sets, report = _heldout_walks(bench, cfg, net.config, say)
    # the training run's walks come from one generator in order, so its first walks are these
    train_sub = render_walks(bench, train_tasks, min(cfg.walks, cfg.heldout), np.random.default_rng(cfg.seed),
                             net.config)
    row = _round_row(net, getattr(net, "meta", {}).get("steps"), train_sub, instr, sets)
    row["seconds"] = time.perf_counter() - t0
    report["args"]["checkpoint"] = str(path)
    report["views"] = {"train": len(train_sub.views), **report["views"]}
    report["rounds"].append(row)
    report.update(parameters=net.num_params(), macs_per_view=view_macs(net), seconds=row["seconds"])
    say(round_line(row))
    return report


def train_view_path(cfg: ViewPathTrainConfig, bench=None, log: Callable[[str], None] | None = _print) -> dict:
    """Train a view path on `cfg.walks` near-target walks of train_seen and report its heading error on
    `cfg.heldout` walks of each held-out split (and at states >= FAR_M m) before training and after each
    of `cfg.rounds` rounds. With `cfg.out` set, writes the checkpoint (`save_viewpath`; meta: steps, walks,
    rows, args) and then a JSON report beside it (.json, unless not `cfg.write_report`), both atomically.
    `bench`: a Benchmark instead of `cfg.data`'s. Returns the report: args, rounds (rows), rule, views,
    parameters, macs_per_view, seconds."""
    from hett_uav.io import write_json
    from hett_uav.policy.text import Vocabulary
    from hett_uav.policy.viewpath import save_viewpath, view_macs

    say = log or (lambda line: None)
    out = check_writable(cfg.out) if cfg.out and not cfg.rule_only else None
    if cfg.threads > 0:
        torch.set_num_threads(cfg.threads)
    t0 = time.perf_counter()
    bench, train_tasks = _train_tasks(cfg, bench)
    vcfg = ViewPathConfig(cue_channels=cfg.cue_channels, channels=cfg.channels)
    sets, report = _heldout_walks(bench, cfg, vcfg, say)
    if cfg.rule_only:
        report["seconds"] = time.perf_counter() - t0
        return report
    vocab = Vocabulary.build(t.instruction for t in train_tasks)  # as HETT's trainer builds its own
    sources = [(bench, train_tasks)] + _extra_sources(cfg, bench)
    train, instr, report["train_maps"] = _training_walks(sources, cfg, vcfg)
    sub = np.arange(min(len(train.views), 8 * cfg.heldout))
    train_sub = WalkViews(*(getattr(train, f)[sub] for f in WALK_FIELDS))
    report["views"] = {"train": len(train.views), **report["views"]}
    n_maps = sum(len(m) for m in report["train_maps"].values())
    say(f"{len(train.views)} training views ({cfg.walks} walks of train_seen, {n_maps} maps), held-out "
        + ", ".join(f"{k} {len(v[0].views)}" for k, v in sets.items()) + f"; rendered in {elapsed(t0)}")
    torch.manual_seed(cfg.seed)
    net = ViewPath(vcfg, vocab)  # Trainer._load_view_path checks it is HETT's
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=1e-4)
    schedule = (torch.optim.lr_scheduler.OneCycleLR(opt, cfg.lr, total_steps=cfg.steps, pct_start=0.1)
                if cfg.one_cycle else None)
    gen = torch.Generator().manual_seed(cfg.seed)

    def row_now(steps: int, loss: float | None = None) -> dict:
        row = _round_row(net, steps, train_sub, instr, sets)
        if loss is not None:
            row["loss"] = loss
        row["seconds"] = time.perf_counter() - t0
        return row

    rows = report["rounds"]
    rows.append(row_now(0))
    say(round_line(rows[0]))
    done = 0
    for r in range(cfg.rounds):
        n = cfg.steps * (r + 1) // cfg.rounds - done
        losses = train_steps(net, opt, train, instr, n, cfg.batch, gen, cfg.label_sigma, schedule, cfg.flip)
        done += n
        rows.append(row_now(done, float(np.mean(losses[-50:]))))
        say(round_line(rows[-1]))
        if out is not None and (cfg.save_every_round or r == cfg.rounds - 1):
            save_viewpath(out, net, {"steps": done, "walks": cfg.walks, "rows": rows, "args": asdict(cfg)})
    report.update(parameters=net.num_params(), macs_per_view=view_macs(net), seconds=time.perf_counter() - t0)
    say(f"view path: {net.num_params()} parameters, {view_macs(net) / 1e6:.0f} M multiply-adds a view, "
        f"{elapsed(t0)} in all")
    if out is not None and cfg.write_report:
        write_json(out.with_suffix(".json"), report, indent=1)
    return report
