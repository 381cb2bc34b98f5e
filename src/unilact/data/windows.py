"""Training windows over a `FrameCache` (torch Datasets); none crosses an episode boundary.

- `PairWindows` (stage 1): (o_t, o_{t+H}) RGB and depth, with the actions in between for probes.
- `PolicyWindows` (stages 2-3): o_t RGB, instruction, latent targets at t, and the action chunk
  a_t .. a_{t+k-1} with a mask that is False past the episode's end.

Random-shift augmentation draws one shift per sample and applies it to every image of the sample
(both frames, RGB and depth), so the modalities never drift apart. With `features` (a frozen
encoder's precomputed outputs, `unilact.data.features`) each item also carries `feat_<modality>`,
the encoder's rows for its frames; those are of unshifted frames, so augmentation must be off.
"""

from __future__ import annotations

import zlib

import numpy as np
import torch
from torch.utils.data import Dataset

from unilact.data import depth as depth_norm
from unilact.data.cache import FrameCache
from unilact.errors import DatasetError, did_you_mean

ROLES_ALL = ("video", "demo")


def select_episodes(cache: FrameCache, roles=ROLES_ALL, episodes=None) -> list[int]:
    """Indices of the cache's episodes with a role in `roles` (and in `episodes`, if given)."""
    keep = set(range(len(cache.episodes))) if episodes is None else set(episodes)
    return [i for i, e in enumerate(cache.episodes) if e["role"] in roles and i in keep]


def seen_tasks(episodes: list[dict]) -> set[str]:
    """Tasks with at least one action-labelled `demo` episode (the others are video only)."""
    return {e["task_name"] for e in episodes if e["role"] == "demo"}


def held_out_count(n: int, holdout: float) -> int:
    """Episodes of one (task, role) group of `n` that `split_episodes` holds out."""
    return min(n - 1, max(1, round(holdout * n))) if holdout > 0 and n > 1 else 0


def split_episodes(cache: FrameCache, holdout: float, seed: int = 0, roles=ROLES_ALL) -> tuple[list[int], list[int]]:
    """-> (train, held-out) indices of the episodes with a role in `roles`, from the one split of
    the dataset that every stage uses (`data.holdout`, `data.split_seed`): per task and role,
    round(holdout * n) episodes (at least one when there are two or more) are held out, drawn from
    (seed, task, role) alone. Asking for some roles gives the same held-out episodes of those roles
    as asking for all, so stage 3's held-out demos are held out of stages 1-2 as well."""
    groups: dict[tuple[str, str], list[int]] = {}
    for i, e in enumerate(cache.episodes):
        groups.setdefault((e["task_name"], e["role"]), []).append(i)
    train, held = [], []
    for (task, role), ids in groups.items():
        if role not in roles:
            continue
        rng = np.random.default_rng([seed, zlib.crc32(task.encode()), zlib.crc32(role.encode())])
        ids = [int(i) for i in rng.permutation(ids)]
        k = held_out_count(len(ids), holdout)
        held += ids[:k]
        train += ids[k:]
    return sorted(train), sorted(held)


def cap_demos(cache: FrameCache, episodes: list[int], per_task: int | None, seed: int = 0) -> list[int]:
    """`episodes` (a training split) with at most `per_task` demo episodes of each task kept
    (None: all). Each task's training demos are put in one order drawn from (seed, task) alone and
    the first `per_task` kept, so a smaller budget's demos are a subset of a larger one's and every
    variant and policy seed of a study gets the same ones. Episodes of other roles pass unchanged;
    only `episodes` are drawn from, so the held-out split never changes."""
    if per_task is None:
        return sorted(episodes)
    by_task: dict[str, list[int]] = {}
    keep = [i for i in episodes if cache.episodes[i]["role"] != "demo"]
    for i in sorted(episodes):
        if cache.episodes[i]["role"] == "demo":
            by_task.setdefault(cache.episodes[i]["task_name"], []).append(int(i))
    for task, ids in by_task.items():
        rng = np.random.default_rng([seed, zlib.crc32(task.encode()), zlib.crc32(b"demo budget")])
        keep += [int(i) for i in rng.permutation(ids)[:per_task]]
    return sorted(keep)


def keep_tasks(cache: FrameCache, episodes: list[int], tasks: list[str] | None) -> list[int]:
    """`episodes` of the given tasks only (None: all); a task with no episode in the dataset is an error."""
    if tasks is None:
        return list(episodes)
    known = list(dict.fromkeys(e["task_name"] for e in cache.episodes))
    for t in tasks:
        if t not in known:
            raise DatasetError(
                f"{cache.path}: finetune.tasks names {t!r}, which no episode has"
                f"{did_you_mean(t, known)}; the dataset's tasks: {', '.join(known)}"
            )
    return [i for i in episodes if cache.episodes[i]["task_name"] in tasks]


def demos_per_task(cache: FrameCache, episodes: list[int]) -> dict[str, int]:
    """{task: demo episodes among `episodes`}, tasks in dataset order."""
    counts: dict[str, int] = {}
    for i in episodes:
        e = cache.episodes[i]
        if e["role"] == "demo":
            counts[e["task_name"]] = counts.get(e["task_name"], 0) + 1
    return {t: counts[t] for t in dict.fromkeys(e["task_name"] for e in cache.episodes) if t in counts}


def random_shift(images: list[np.ndarray], pad: int, rng: np.random.Generator) -> list[np.ndarray]:
    """Shift every (T, H, W[, C]) array in `images` by one random (dy, dx) in [-pad, pad],
    replicating the border (DrQ-style); the same shift for all, so RGB and depth stay aligned."""
    if pad == 0:
        return images
    dy, dx = (int(v) for v in rng.integers(-pad, pad + 1, size=2))
    return [_shift_axis(_shift_axis(im, dy, 1), dx, 2) for im in images]


def _shift_axis(im: np.ndarray, d: int, axis: int) -> np.ndarray:
    """out[i] = im[clip(i + d, 0, n - 1)] along `axis`, with slice copies (4x faster than indexing)."""
    if d == 0:
        return im
    n, out = im.shape[axis], np.empty_like(im)

    def at(a, b):
        key = [slice(None)] * im.ndim
        key[axis] = slice(a, b)
        return tuple(key)

    if d > 0:
        out[at(0, n - d)] = im[at(d, n)]
        out[at(n - d, n)] = im[at(n - 1, n)]
    else:
        out[at(-d, n)] = im[at(0, n + d)]
        out[at(0, -d)] = im[at(0, 1)]
    return out


class _Windows(Dataset):
    def __init__(self, cache: FrameCache, roles, episodes, shift: int, seed: int, features: dict | None = None):
        if features and shift:
            raise DatasetError("precomputed encoder features are of unshifted frames; use augment shift 0 with them")
        self.cache, self.shift, self.seed, self.epoch = cache, shift, seed, 0
        self.features = features or {}  # {modality: (N, L, F) array}
        self.episode_ids = select_episodes(cache, roles, episodes)
        self.frame_episode = cache.episode_of_frame()  # (N,) episode of every cached frame

    def set_epoch(self, epoch: int) -> None:
        """New augmentation draws per epoch (the training loop passes its step), deterministic
        given (seed, epoch, index)."""
        self.epoch = epoch

    def _rng(self, i: int) -> np.random.Generator:
        return np.random.default_rng((self.seed, self.epoch, i))


class PairWindows(_Windows):
    """Stage-1 samples: every t of the chosen episodes with t + H inside the same episode.

    Item: rgb (2, 3, S, S) uint8 [o_t, o_{t+H}]; depth (2, 1, S, S) float32 in [0, 1] and
    depth_valid (2, 1, S, S) bool when the cache has depth; actions (H, A) float32 = a_t..a_{t+H-1}
    and has_actions (for latent-to-action probes only); episode, t (frame within the episode);
    feat_<m> (2, L, F) for each modality in `features`.
    """

    def __init__(
        self,
        cache: FrameCache,
        offset: int,
        roles=ROLES_ALL,
        episodes=None,
        shift: int = 0,
        seed: int = 0,
        invalid_fill: float = 1.0,
        features: dict | None = None,
    ):
        super().__init__(cache, roles, episodes, shift, seed, features)
        if offset < 1:
            raise DatasetError(f"frame offset H={offset} must be >= 1")
        self.offset, self.invalid_fill = offset, invalid_fill
        starts = []
        for i in self.episode_ids:
            e = cache.episodes[i]
            starts.append(np.arange(e["start"], e["start"] + e["length"] - offset))
        self.index = np.concatenate(starts) if starts else np.zeros(0, np.int64)  # global frame of o_t

    def __len__(self) -> int:
        return len(self.index)

    def __getitem__(self, i: int) -> dict:
        g = int(self.index[i])
        pair = [g, g + self.offset]
        images = [self.cache.rgb[pair]]  # (2, S, S, 3)
        if self.cache.depth is not None:
            images.append(self.cache.depth[pair])  # (2, S, S) codes
        images = random_shift(images, self.shift, self._rng(i))
        ep = int(self.frame_episode[g])
        item = {
            "rgb": torch.from_numpy(np.ascontiguousarray(images[0].transpose(0, 3, 1, 2))),
            "actions": torch.from_numpy(np.array(self.cache.actions[g : g + self.offset])),
            "has_actions": bool(self.cache.episodes[ep]["has_actions"]),
            "episode": ep,
            "t": g - self.cache.episodes[ep]["start"],
        }
        if self.cache.depth is not None:
            codes = images[1][:, None]
            item["depth"] = torch.from_numpy(depth_norm.decode(codes, self.invalid_fill))
            item["depth_valid"] = torch.from_numpy(codes > 0)
        for m, feats in self.features.items():
            item[f"feat_{m}"] = torch.from_numpy(np.asarray(feats[pair]))
        return item


class PolicyWindows(_Windows):
    """Stage-2/3 samples: every t of the chosen episodes; with `require_labels` (stage 2) only
    those where all `labels` are defined (the last H frames of an episode have none).

    Item: rgb (3, S, S) uint8 = o_t; instruction str; latent targets {name: (tokens,) int64, -1 =
    no label}; latent_valid bool (every label defined at t); actions (k, A) float32 =
    a_t..a_{t+k-1}, zero-padded; action_mask (k,) bool (False = padding or an episode without
    actions); episode, t; feat_rgb (L, F) with RGB `features`.
    """

    def __init__(
        self,
        cache: FrameCache,
        chunk: int,
        roles=ROLES_ALL,
        episodes=None,
        labels=(),
        shift: int = 0,
        seed: int = 0,
        features: dict | None = None,
        require_labels: bool = True,
    ):
        super().__init__(cache, roles, episodes, shift, seed, features)
        self.chunk = chunk
        self.label_names = list(labels)
        self.labels = {}
        for name in self.label_names:
            arr = cache.labels(name)
            if arr is None:
                raise DatasetError(f"{cache.path}: no latent labels {name!r}; run `unilact label` first")
            self.labels[name] = arr
        frames = [
            np.arange(cache.episodes[i]["start"], cache.episodes[i]["start"] + cache.episodes[i]["length"])
            for i in self.episode_ids
        ]
        index = np.concatenate(frames) if frames else np.zeros(0, np.int64)
        valid = np.ones(len(index), bool)
        for arr in self.labels.values():
            valid &= (np.asarray(arr[index]) >= 0).all(axis=1)
        self.index = index[valid] if require_labels else index
        self.latent_valid = np.zeros(len(cache), bool)  # per cached frame: every label defined there
        self.latent_valid[index[valid]] = True

    def __len__(self) -> int:
        return len(self.index)

    def sample_tasks(self) -> np.ndarray:
        """(len(self),) int: each sample's task, numbered in dataset order (`finetune.task_balance`)."""
        names = list(dict.fromkeys(e["task_name"] for e in self.cache.episodes))
        episode_task = np.array([names.index(e["task_name"]) for e in self.cache.episodes])
        return episode_task[self.frame_episode[self.index]]

    def __getitem__(self, i: int) -> dict:
        g = int(self.index[i])
        ep = int(self.frame_episode[g])
        meta = self.cache.episodes[ep]
        end = meta["start"] + meta["length"]
        (rgb,) = random_shift([self.cache.rgb[g : g + 1]], self.shift, self._rng(i))
        rgb = rgb[0]  # (S, S, 3)
        n = min(self.chunk, end - g)
        actions = np.zeros((self.chunk, self.cache.actions.shape[1]), np.float32)
        actions[:n] = self.cache.actions[g : g + n]
        mask = np.zeros(self.chunk, bool)
        mask[:n] = meta["has_actions"]
        item = {
            "rgb": torch.from_numpy(np.ascontiguousarray(rgb.transpose(2, 0, 1))),
            "instruction": meta["instruction"],
            "targets": {k: torch.from_numpy(np.asarray(v[g], np.int64)) for k, v in self.labels.items()},
            "latent_valid": bool(self.latent_valid[g]),
            "actions": torch.from_numpy(actions),
            "action_mask": torch.from_numpy(mask),
            "episode": ep,
            "t": g - meta["start"],
        }
        if "rgb" in self.features:
            item["feat_rgb"] = torch.from_numpy(np.array(self.features["rgb"][g]))
        return item
