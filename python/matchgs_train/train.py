"""Train a matcher: ``python -m matchgs_train.train --out RUN [options]`` (python/README.md).

Seeded and resumable: the data of step k depends only on (seed, k, rank), a checkpoint holds the
model, optimizer, step and wall time, and re-running the same command continues from the last
checkpoint (``--steps`` may be raised to train longer; other options must not change). Logs:
``RUN/log.csv`` (one row per step), ``RUN/loss.png``; ``RUN/final.pt`` and
``RUN/model.safetensors`` (for ``matchgs convert``) at the end.

Schedule: ``--coarse-steps`` without the fine losses (about twice the throughput; the coarse
stage needs the most steps), then coarse + fine; the alignment runs throughout. AdamW, linear warm-up, cosine decay over
``--steps``. CPU by default, bf16 autocast where the CPU has it; ``--device cuda`` and
``torchrun --nproc_per_node N -m matchgs_train.train ...`` (data-parallel, gradients averaged
over ranks) when several GPUs are available.
"""
from __future__ import annotations

import argparse
import csv
import json
import math
import os
import sys
import time

import numpy as np
import torch
import torch.distributed as dist

from . import arch as arch_mod
from .data import (HomographyPhotos, SplatScenes, coarse_gt, fine_gt, loftr_fine_gt, overlap_weight, splat_roots,
                   world_points)
from .losses import coarse_loss, fine_losses, loftr_fine_loss
from .voxel import VoxelEncoder, info_nce, select_gaussians, snap_to_gaussians

# Options that define the run (a resume with other values is refused).
FIXED = ("arch", "size", "data", "homography_share", "batch", "lr", "weight_decay", "warmup",
         "coarse_steps", "align", "tau", "lambda_v", "lambda_q", "seed", "fine_matches",
         "align_matches", "gaussian_cap", "fine_w", "fine2_w", "neg_w", "init", "train", "overlap_weight")
# What a run written before an option existed used (so that it still resumes).
FIXED_BEFORE = {"overlap_weight": False}


def parse_args(argv=None):
    p = argparse.ArgumentParser(prog="python -m matchgs_train.train", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True, help="run folder (checkpoints, logs, exported model)")
    p.add_argument("--data", action="append", default=[],
                   help="splat dataset folder(s) or glob(s) (matchgs datagen run output); repeatable")
    p.add_argument("--homography-share", type=float, default=0.5,
                   help="share of pairs from photo homographies (1.0 without --data)")
    p.add_argument("--arch", default="robot",
                   help="robot, robot-upstream-window, robot-nohead (EfficientLoFTR); loftr, loftr-tiny, "
                        "loftr-nohead (MatchGS_LoFTR, the original LoFTR); or a JSON architecture file")
    p.add_argument("--size", default="320x256", help="training size WxH (multiples of 32)")
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--coarse-steps", type=int, default=1000, help="first steps with the coarse loss only")
    p.add_argument("--batch", type=int, default=2)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--weight-decay", type=float, default=0.01)
    p.add_argument("--warmup", type=int, default=100)
    p.add_argument("--align", choices=["none", "intra", "cross"], default="intra",
                   help="patch-voxel InfoNCE: off, intra-scene negatives (paper default), cross-scene")
    p.add_argument("--tau", type=float, default=0.1, help="InfoNCE temperature")
    p.add_argument("--lambda-v", type=float, default=0.25, help="weight of L_voxel")
    p.add_argument("--lambda-q", type=float, default=0.25, help="weight of L_patch")
    p.add_argument("--fine-w", type=float, default=1.0, help="weight of the stage-1 fine loss (EfficientLoFTR)")
    p.add_argument("--fine2-w", type=float, default=1.0,
                   help="weight of the stage-2 (sub-pixel) loss; for LoFTR, of its one fine loss (l2 with std weighting)")
    p.add_argument("--neg-w", type=float, default=1.0, help="weight of the coarse negative term")
    p.add_argument("--fine-matches", type=int, default=96, help="ground-truth windows per pair for the fine losses")
    p.add_argument("--overlap-weight", action="store_true",
                   help="weight the coarse and stage-1 fine positives by how squarely their warp lands "
                        "(upstream EfficientLoFTR's COARSE_/FINE_OVERLAP_WEIGHT)")
    p.add_argument("--align-matches", type=int, default=128, help="correspondences per pair for the alignment")
    p.add_argument("--gaussian-cap", type=int, default=30000, help="Gaussians per pair fed to the voxel encoder")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--init", default=None, metavar="CKPT",
                   help="start from the weights of this checkpoint, final.pt or .mgw file (fresh optimizer "
                        "and schedule; a .mgw brings its fused backbone, see python/README.md)")
    p.add_argument("--train", choices=["all", "fine"], default="all",
                   help="fine: train the fine FPN only, with the fine losses; backbone, transformer and head "
                        "stay frozen, so the coarse matches do not change (needs --align none)")
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: all cores)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--no-bf16", action="store_true", help="train in f32 (bf16 autocast is the default)")
    p.add_argument("--ckpt-every", type=int, default=100, help="checkpoint every N steps")
    p.add_argument("--max-minutes", type=float, default=0, help="stop (resumable) after this wall time")
    p.add_argument("--until", type=int, default=0, metavar="STEP",
                   help="stop (resumable, with a checkpoint) at this step of the --steps schedule")
    p.add_argument("--quiet", action="store_true")
    return p.parse_args(argv)


def resolve_arch(name: str) -> dict:
    if name == "robot":
        return dict(arch_mod.ROBOT)
    if name == "robot-upstream-window":  # stage 1 of the shipped default model (models/README.md)
        return dict(arch_mod.ROBOT, fine_centred=False)
    if name == "robot-nohead":
        a = dict(arch_mod.ROBOT)
        a["head"] = None
        return a
    if name in ("loftr", "loftr-tiny", "loftr-nohead"):  # MatchGS_LoFTR (loftr_model.py)
        from .loftr_model import LOFTR, LOFTR_TINY
        a = dict(LOFTR_TINY if name == "loftr-tiny" else LOFTR)
        if name == "loftr-nohead":
            a["head"] = None
        return a
    with open(name) as f:
        return json.load(f)


def mgw_arch(path: str, arch: dict, arch_name: str) -> dict:
    """The architecture of a ``.mgw`` to start from: its shapes must be those of ``--arch``; the
    parameter-free choices (``fine_centred``, ``regress_temperature``) are taken from ``--arch``."""
    from .mgw import MgwError, arch_of, read_mgw

    try:
        file_arch = arch_of(read_mgw(path)[0])
    except (OSError, MgwError, KeyError) as e:
        sys.exit(f"train: --init {path}: {e}")
    shapes = lambda d: {k: d.get(k) for k in ("num_blocks", "block_dims", "nhead", "layer_names", "npe")}  # noqa: E731
    fh = file_arch["head"]
    want = arch.get("head")
    if want:  # the file knows d2 + d3, and d2 only where it carries head.d2
        want = dict(transformed=want["d2"] + want["d3"], d2=want["d2"] if fh and fh["d2"] is not None else None,
                    embed_dim=want["embed_dim"], out_dim=want["out_dim"])
    if shapes(file_arch) != shapes(arch) or fh != want:
        sys.exit(f"train: --init {path}: its architecture {shapes(file_arch)}, head {fh} "
                 f"is not --arch {arch_name}: {shapes(arch)}, head {want}")
    return dict(arch, backbone_deploy=True)


def lr_at(step: int, a) -> float:
    if step < a.warmup:
        return a.lr * (step + 1) / a.warmup
    t = (step - a.warmup) / max(1, a.steps - a.warmup)
    return a.lr * 0.5 * (1 + math.cos(math.pi * min(t, 1.0)))


class Trainer:
    def __init__(self, a):
        self.a = a
        self.rank = int(os.environ.get("RANK", 0))
        self.world = int(os.environ.get("WORLD_SIZE", 1))
        if self.world > 1:
            dist.init_process_group("nccl" if a.device.startswith("cuda") else "gloo")
        self.dev = torch.device(a.device if not a.device.startswith("cuda") or self.world == 1
                                else f"cuda:{int(os.environ.get('LOCAL_RANK', 0))}")
        W, H = (int(v) for v in a.size.lower().split("x"))
        if W % 32 or H % 32:
            sys.exit(f"train: --size {a.size}: both sides must be multiples of 32")
        self.size = (W, H)
        self.arch = resolve_arch(a.arch)
        init_ck = None
        self.is_loftr = self.arch.get("kind") == "loftr"
        if self.is_loftr and a.init and a.init.endswith(".mgw"):
            sys.exit("train: --init FILE.mgw starts EfficientLoFTR architectures only (a LoFTR .mgw holds "
                     "folded BatchNorms); start a LoFTR run from a checkpoint or final.pt")
        if a.init and a.init.endswith(".mgw"):
            self.arch = mgw_arch(a.init, self.arch, a.arch)
        elif a.init:
            init_ck = torch.load(a.init, map_location=self.dev, weights_only=False)
            if init_ck.get("arch", {}).get("backbone_deploy"):  # a run that started from a .mgw
                self.arch["backbone_deploy"] = True
        if a.train == "fine" and a.align != "none":
            sys.exit("train: --train fine freezes the head: use --align none")
        if a.align != "none" and not self.arch.get("head"):
            sys.exit("train: --align needs an architecture with the patch head (use --align none)")
        roots = splat_roots(a.data)
        if a.data and not roots:
            sys.exit(f"train: no dataset folder matches {a.data}")
        self.splat = SplatScenes(roots, self.size) if roots else None
        self.photos = HomographyPhotos(size=self.size)
        self.share = a.homography_share if self.splat else 1.0
        torch.manual_seed(a.seed)
        self.model = arch_mod.build_matcher(self.arch).to(self.dev)
        self.voxel = (VoxelEncoder(out_dim=self.arch["head"]["out_dim"]).to(self.dev)
                      if a.align != "none" else None)
        if a.init:
            self.init_from(a.init, init_ck)
        if a.train == "fine":
            fine = getattr(self.model, "fine_prefixes", ("loftr.fine_preprocess.",))
            for name, p in self.model.named_parameters():
                p.requires_grad_(name.startswith(fine))
        params = [p for p in self.model.parameters() if p.requires_grad]  # (LoFTR: the head's unused lambda is not)
        params += list(self.voxel.parameters()) if self.voxel else []
        self.opt = torch.optim.AdamW(params, lr=a.lr, weight_decay=a.weight_decay)
        self.params = params
        self.step, self.wall = 0, 0.0
        self.bf16 = not a.no_bf16 and (self.dev.type == "cuda" or _cpu_has_bf16())
        if self.world > 1:  # same start on every rank; gradients averaged by hand (see train_step)
            for p in params:
                dist.broadcast(p.data, 0)

    def init_from(self, path: str, ck):
        """Weights (model, and the voxel encoder where both have one) of another run (``ck``, its
        loaded checkpoint) or of a ``.mgw`` (``ck`` None); the architecture may differ only in
        what holds no parameters (e.g. ``regress_temperature``)."""
        if ck is None:
            try:
                arch_mod.load_mgw_weights(self.model, path)
            except ValueError as e:
                sys.exit(f"train: --init {path}: {e}")
            return
        try:
            self.model.load_state_dict(ck["model"])
        except RuntimeError as e:
            sys.exit(f"train: --init {path}: its weights do not fit --arch {self.a.arch}: {e}")
        if self.voxel is not None and ck.get("voxel"):
            self.voxel.load_state_dict(ck["voxel"])

    # --------------------------------------------------------------------------------------
    def config(self) -> dict:
        return {k: getattr(self.a, k) for k in FIXED}

    def ckpt_path(self):
        return os.path.join(self.a.out, "checkpoint.pt")

    def save(self):
        if self.rank:
            return
        ck = dict(arch=self.arch, model=self.model.state_dict(), opt=self.opt.state_dict(),
                  voxel=self.voxel.state_dict() if self.voxel else None, step=self.step,
                  wall=self.wall, config=self.config(), steps=self.a.steps)
        tmp = self.ckpt_path() + ".tmp"
        torch.save(ck, tmp)
        os.replace(tmp, self.ckpt_path())
        plot_log(self.a.out)

    def load(self):
        if not os.path.exists(self.ckpt_path()):
            return
        ck = torch.load(self.ckpt_path(), map_location=self.dev, weights_only=False)
        was = lambda k: ck["config"].get(k, FIXED_BEFORE.get(k))  # noqa: E731
        diff = {k: (was(k), v) for k, v in self.config().items() if was(k) != v}
        if diff:
            sys.exit(f"train: {self.a.out} holds a run with other options {diff} "
                     "(use another --out, or the same options to resume)")
        self.model.load_state_dict(ck["model"])
        if self.voxel:
            self.voxel.load_state_dict(ck["voxel"])
        self.opt.load_state_dict(ck["opt"])
        self.step, self.wall = ck["step"], ck["wall"]
        if not self.a.quiet and not self.rank:
            print(f"resuming {self.a.out} at step {self.step} ({self.wall / 60:.1f} min trained)", flush=True)

    # --------------------------------------------------------------------------------------
    def batch(self, rng):
        samples = []
        while len(samples) < self.a.batch:
            src = self.photos if (self.splat is None or rng.random() < self.share) else self.splat
            s = src.sample(rng)
            i, j, w = coarse_gt(s, with_overlap=True)
            if len(i) >= 16:
                samples.append((s, i, j, w))
        return samples

    def train_step(self, rng):
        a, dev = self.a, self.dev
        samples = self.batch(rng)
        W, H = self.size
        wc = W // 8
        im0 = torch.from_numpy(np.stack([s.image0 for s, _, _, _ in samples]))[:, None].to(dev)
        im1 = torch.from_numpy(np.stack([s.image1 for s, _, _, _ in samples]))[:, None].to(dev)
        b = torch.cat([torch.full((len(i),), k, dtype=torch.long) for k, (_, i, _, _) in enumerate(samples)]).to(dev)
        gi = torch.from_numpy(np.concatenate([i for _, i, _, _ in samples])).to(dev)
        gj = torch.from_numpy(np.concatenate([j for _, _, j, _ in samples])).to(dev)
        gw = torch.from_numpy(np.concatenate([w for _, _, _, w in samples])).to(dev) if a.overlap_weight else None
        fine_only = a.train == "fine"
        full = fine_only or self.step >= a.coarse_steps
        logs = {}
        with torch.autocast(device_type=dev.type, dtype=torch.bfloat16, enabled=self.bf16):
            model = self.model
            with torch.set_grad_enabled(not fine_only):
                co = model.coarse(im0, im1)
                lc, acc = coarse_loss(co["sim"], b, gi, gj, a.neg_w, gw)
            loss = 0.0 if fine_only else lc
            logs.update(coarse=lc.item(), coarse_acc=acc.item())
            if full and self.is_loftr:
                l2, facc = self.loftr_fine(samples, co, rng, wc)
                loss = loss + a.fine2_w * l2
                logs.update(fine2=l2.item(), fine_acc=facc.item())
            elif full:
                fb, fi, fj, rows, cols, res, val = [], [], [], [], [], [], []
                for k, (s, i, j, _) in enumerate(samples):
                    pick = rng.choice(len(i), min(a.fine_matches, len(i)), replace=False)
                    row, col, resid, valid = fine_gt(s, i[pick], j[pick], wc)
                    fb.append(np.full(len(pick), k)); fi.append(i[pick]); fj.append(j[pick])  # noqa: E702
                    rows.append(row); cols.append(col); res.append(resid); val.append(valid)  # noqa: E702
                t = lambda x: torch.from_numpy(np.concatenate(x)).to(dev)  # noqa: E731
                fb, fi, fj, row, col, resid, valid = (t(x) for x in (fb, fi, fj, rows, cols, res, val))
                w0, w1 = model.fine_windows(co, fb, fi, fj)
                logp_f, ff = model.fine_scores(w0, w1)
                m_sel, l_sel = torch.nonzero(valid, as_tuple=True)
                expec = model.expectation(ff, m_sel, l_sel, row[m_sel, l_sel], col[m_sel, l_sel])
                fw = t([overlap_weight(r) for r in res]) if a.overlap_weight else None
                l1, l2, facc = fine_losses(logp_f, expec, row, col, resid, valid, m_sel, l_sel, fw)
                loss = loss + a.fine_w * l1 + a.fine2_w * l2
                logs.update(fine1=l1.item(), fine2=l2.item(), fine_acc=facc.item())
            if self.voxel is not None:
                al = self.alignment(samples, co, rng, wc)
                if al is not None:
                    lv, lq = al
                    loss = loss + a.lambda_v * lv + a.lambda_q * lq
                    logs.update(nce_v=lv.item(), nce_q=lq.item())
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        if self.world > 1:  # data-parallel: every rank saw its own batch (seeded by rank)
            for p in self.params:
                if p.grad is None:
                    p.grad = torch.zeros_like(p)
                dist.all_reduce(p.grad)
                p.grad /= self.world
        torch.nn.utils.clip_grad_norm_(self.params, 1.0)
        for g in self.opt.param_groups:
            g["lr"] = lr_at(self.step, a)
        self.opt.step()
        logs.update(loss=loss.item(), lr=lr_at(self.step, a),
                    splat=sum(s.source == "splat" for s, _, _, _ in samples))
        return logs

    def loftr_fine(self, samples, co, rng, wc):
        """LoFTR's fine loss (``losses.loftr_fine_loss``) at up to ``--fine-matches`` ground-truth
        coarse matches per pair (upstream pads its predictions with ground truth in training;
        here the fine stage sees ground-truth matches only, as the EfficientLoFTR fine losses)."""
        dev = self.dev
        fb, fi, fj, gts, vals = [], [], [], [], []
        for k, (s, i, j, _) in enumerate(samples):
            pick = rng.choice(len(i), min(self.a.fine_matches, len(i)), replace=False)
            gt, valid = loftr_fine_gt(s, i[pick], j[pick], wc, self.model.W)
            fb.append(np.full(len(pick), k)); fi.append(i[pick]); fj.append(j[pick])  # noqa: E702
            gts.append(gt); vals.append(valid)  # noqa: E702
        t = lambda x: torch.from_numpy(np.concatenate(x)).to(dev)  # noqa: E731
        expec = self.model.fine_expectation(co, t(fb), t(fi), t(fj))
        return loftr_fine_loss(expec, t(gts), t(vals))

    def alignment(self, samples, co, rng, wc):
        """InfoNCE between voxel embeddings and the patch embeddings at ground-truth matches."""
        vs, qa, qb, groups = [], [], [], []
        for k, (s, i, j, _) in enumerate(samples):
            if s.source != "splat" or s.gaussians is None:
                continue
            pick = rng.choice(len(i), min(self.a.align_matches, len(i)), replace=False)
            ii, jj = i[pick], j[pick]
            g = s.gaussians
            q = snap_to_gaussians(g, world_points(s, ii, wc))
            feats, vox = select_gaussians(g, q, self.a.gaussian_cap, rng)
            if len(feats) == 0:
                continue
            v = self.voxel(torch.from_numpy(feats).to(self.dev), torch.from_numpy(vox).to(self.dev),
                           torch.from_numpy(q).to(self.dev))
            vs.append(v)
            qa.append(co["q0"][k, torch.from_numpy(ii).to(self.dev)])
            qb.append(co["q1"][k, torch.from_numpy(jj).to(self.dev)])
            groups.append(torch.full((len(ii),), s.scene if self.a.align == "intra" else 0, dtype=torch.long))
        if not vs:
            return None
        return info_nce(torch.cat(vs), torch.cat(qa), torch.cat(qb), torch.cat(groups).to(self.dev), self.a.tau)

    # --------------------------------------------------------------------------------------
    def run(self):
        a = self.a
        os.makedirs(a.out, exist_ok=True)
        self.load()
        if not self.rank:
            with open(os.path.join(a.out, "config.json"), "w") as f:
                json.dump(dict(self.config(), steps=a.steps, arch_resolved=self.arch,
                               parameters=arch_mod.count_parameters(self.model)), f, indent=1)
        log_path = os.path.join(a.out, "log.csv")
        fields = ["step", "wall_s", "loss", "coarse", "coarse_acc", "fine1", "fine_acc", "fine2", "nce_v",
                  "nce_q", "lr", "splat", "step_s"]
        if self.step == 0 and not self.rank:
            with open(log_path, "w", newline="") as f:
                csv.writer(f).writerow(fields)
        elif not self.rank and os.path.exists(log_path):  # drop the rows logged after the checkpoint
            rows = list(csv.reader(open(log_path, newline="")))
            with open(log_path, "w", newline="") as f:
                csv.writer(f).writerows([rows[0]] + [r for r in rows[1:] if r and int(r[0]) < self.step])
        start = time.time()
        session_start_wall = self.wall
        bar = _Progress(a.steps, self.step, quiet=a.quiet or self.rank > 0)
        self.model.train()
        if a.train == "fine":  # frozen parts in eval mode (no BatchNorm statistics updates)
            for part in (self.model.loftr.backbone, self.model.loftr.loftr_coarse, self.model.head):
                if part is not None:
                    part.eval()
        while self.step < a.steps:
            if a.until and self.step >= a.until:
                print(f"stopped at --until {a.until} (checkpoint {self.ckpt_path()}); a higher --until or none "
                      "continues the schedule", flush=True)
                return False
            t0 = time.time()
            rng = np.random.default_rng([a.seed, self.step, self.rank])
            logs = self.train_step(rng)
            dt = time.time() - t0
            self.wall = session_start_wall + (time.time() - start)
            logs.update(step=self.step, wall_s=round(self.wall, 2), step_s=round(dt, 3))
            if not self.rank:
                with open(log_path, "a", newline="") as f:
                    csv.writer(f).writerow([_fmt(logs.get(k, "")) for k in fields])
            self.step += 1
            bar.update(self.step, logs)
            out_of_time = a.max_minutes and (time.time() - start) / 60 >= a.max_minutes
            if self.step % a.ckpt_every == 0 or self.step in (a.steps, a.until) or out_of_time:
                self.save()
            if out_of_time:
                print(f"\nstopped after --max-minutes {a.max_minutes} at step {self.step}; "
                      "run the same command to resume", flush=True)
                return False
        bar.close()
        if not self.rank:
            self.model.eval()
            torch.save(dict(arch=self.arch, model=self.model.state_dict(), step=self.step, wall=self.wall),
                       os.path.join(a.out, "final.pt"))
            from safetensors.torch import save_file
            meta = None
            if self.is_loftr:  # its configuration in the metadata: `matchgs convert --strict` needs nothing else
                from .export import convert_config
                from .tools.export_state_dict import CONFIG_KEY, json_line
                meta = {CONFIG_KEY: json_line(convert_config(self.model))}
            save_file(self.model.export_state_dict(), os.path.join(a.out, "model.safetensors"), metadata=meta)
            plot_log(a.out)
            print(f"done: {self.step} steps, {self.wall / 60:.1f} min; {a.out}/final.pt, "
                  f"{a.out}/model.safetensors (matchgs convert it"
                  + (", with --fine-centred-window)" if self.model.centred else ")"), flush=True)
            if self.is_loftr:
                print("  (LoFTR: the patch head is training-only and is not exported)", flush=True)
        return True


def _cpu_has_bf16() -> bool:
    try:
        flags = open("/proc/cpuinfo").read()
        return "avx512_bf16" in flags or "amx_bf16" in flags
    except OSError:
        return False


def _fmt(v):
    return f"{v:.5g}" if isinstance(v, float) else v


class _Progress:
    """One status line (tqdm-like, no dependency): step, rate, ETA, running losses."""

    def __init__(self, total, done, quiet):
        self.total, self.quiet, self.t0, self.done0 = total, quiet, time.time(), done
        self.ema = {}

    def update(self, step, logs):
        for k in ("loss", "coarse_acc", "fine_acc"):
            if k in logs:
                self.ema[k] = logs[k] if k not in self.ema else 0.95 * self.ema[k] + 0.05 * logs[k]
        if self.quiet:
            return
        rate = (step - self.done0) / max(time.time() - self.t0, 1e-9)
        eta = (self.total - step) / max(rate, 1e-9)
        s = " ".join(f"{k} {v:.3f}" for k, v in self.ema.items())
        sys.stderr.write(f"\rstep {step}/{self.total} {rate:.2f} it/s ETA {eta / 60:.1f} min | {s}   ")
        sys.stderr.flush()

    def close(self):
        if not self.quiet:
            sys.stderr.write("\n")


def plot_log(run: str):
    """RUN/loss.png: the running mean of each logged loss and accuracy against the step."""
    path = os.path.join(run, "log.csv")
    if not os.path.exists(path):
        return
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    rows = list(csv.DictReader(open(path)))
    if not rows:
        return
    step = np.array([int(r["step"]) for r in rows])
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for ax, keys in ((axes[0], ("loss", "coarse", "fine1", "fine2", "nce_v", "nce_q")),
                     (axes[1], ("coarse_acc", "fine_acc"))):
        for k in keys:
            y = np.array([float(r[k]) if r.get(k) not in (None, "") else np.nan for r in rows])
            ok = ~np.isnan(y)
            if ok.sum() < 2:
                continue
            n = max(1, min(50, ok.sum() // 10))
            sm = np.convolve(y[ok], np.ones(n) / n, mode="valid")
            ax.plot(step[ok][n - 1:], sm, label=k)
        ax.set_xlabel("step")
        ax.legend()
        ax.grid(alpha=0.3)
    axes[0].set_yscale("log")
    axes[0].set_title("losses (running mean)")
    axes[1].set_title("training accuracy (argmax = ground truth)")
    fig.tight_layout()
    fig.savefig(os.path.join(run, "loss.png"), dpi=90)
    plt.close(fig)


def main(argv=None):
    a = parse_args(argv)
    if a.threads:
        torch.set_num_threads(a.threads)
    done = Trainer(a).run()
    if dist.is_initialized():
        dist.destroy_process_group()
    sys.exit(0 if done else 3)


if __name__ == "__main__":
    main()
