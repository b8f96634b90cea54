"""Offline search data: beliefs with their exact maps and coefficients (docs/conventions.md §6).

A *search* is one ``simulate_search`` run: a target uniform in the field, a random start, a
controller in the loop (greedy one-step MI, the paper's, and optionally a random walk or a
lawnmower for variety), sampled measurements and filter updates. After every measurement we
record the belief (float32), the exact map as a distribution and its Fourier coefficients:

- bearing: maps ``(n, n)`` for both ``fisher`` and ``mutual`` (the controller is the same, so one
  set of searches serves both cases), cosine coefficients ``(K+1, K+1)``;
- fov: the MI map ``(n, n, H)`` and the ``q >= 0`` half of the SE(2) coefficients,
  ``(K+1, 2K+1, K)`` complex64 (the rest follows from conjugate symmetry).

Every search draws from its own generator, ``SeedSequence([seed, purpose, controller])``
spawned once per search, so data are identical whatever the number of worker processes, and
training (purpose 0) and evaluation (purpose 1) streams never overlap. Results are cached in
``data/`` at the repository root (``$ONBOARD_DATA_DIR`` overrides), keyed by everything that
changes them.
"""

from __future__ import annotations

import hashlib
import json
import multiprocessing
import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from models.coefs import half_coefficients
from onboard.geometry import Grid
from onboard.infomaps import ExactMaps
from onboard.mappers import basis_for
from onboard.planning.greedy import GreedyPlanner
from onboard.sensors import Sensor, sensor_from_params
from onboard.simulate import random_start, simulate_search

CONTROLLERS = ("greedy", "random", "lawnmower")
PURPOSES = {"train": 0, "evaluate": 1}
# 2: exact maps of concentrated beliefs without round-off (onboard.infomaps.maps, peak split)
# 3: MI maps of beliefs whose peak rounds to 1.0 no longer eps too low (the peak's deficit read
#    from the residual), and the greedy controller's MI with the same peak split
FORMAT_VERSION = 3


def metrics_for(modality: str) -> tuple[str, ...]:
    return ("fisher", "mutual") if modality == "bearing" else ("mutual",)


@dataclass(frozen=True)
class DataSpec:
    """Everything that determines a data set (and so its cache key)."""

    modality: str
    grid: tuple[float, int, int]  # size_m, n, headings
    sensor: tuple[tuple[str, object], ...]  # sorted sensor params
    r2_order: int
    se2_order: int
    seed: int
    purpose: str
    counts: tuple[tuple[str, int], ...]  # (controller, searches)
    steps: int
    lawnmower: str = "models"  # "models" (random lanes) or "onboard" (the service's planner)

    @classmethod
    def make(cls, grid: Grid, sensor: Sensor, *, seed: int, counts: dict, steps: int = 20,
             purpose: str = "train", r2_order: int = 5, se2_order: int = 17,
             lawnmower: str = "models") -> DataSpec:
        if purpose not in PURPOSES:
            raise ValueError(f"purpose must be one of {list(PURPOSES)}, got {purpose!r}")
        for c in counts:
            if c not in CONTROLLERS:
                raise ValueError(f"controller must be one of {CONTROLLERS}, got {c!r}")
        return cls(
            modality=sensor.modality,
            grid=(float(grid.size_m), int(grid.n), int(grid.headings)),
            sensor=tuple(sorted(sensor.params().items())),
            r2_order=r2_order,
            se2_order=se2_order,
            seed=int(seed),
            purpose=purpose,
            counts=tuple((c, int(counts[c])) for c in CONTROLLERS if counts.get(c, 0) > 0),
            steps=int(steps),
            lawnmower=lawnmower,
        )

    @property
    def grid_obj(self) -> Grid:
        return Grid(size_m=self.grid[0], n=self.grid[1], headings=self.grid[2])

    @property
    def sensor_obj(self) -> Sensor:
        return sensor_from_params(dict(self.sensor))

    def key(self) -> str:
        fields = asdict(self)
        if fields["lawnmower"] == "models":  # the default is left out of keys made before it
            del fields["lawnmower"]
        blob = json.dumps({"v": FORMAT_VERSION, **fields}, sort_keys=True, default=str)
        h = hashlib.sha256(blob.encode()).hexdigest()[:12]
        total = sum(c for _, c in self.counts)
        return f"{self.modality}_{self.purpose}_s{self.seed}_{total}x{self.steps}_{h}"

    def jobs(self) -> list[tuple[DataSpec, str, np.random.SeedSequence]]:
        out = []
        for controller, count in self.counts:
            root = np.random.SeedSequence(
                [self.seed, PURPOSES[self.purpose], CONTROLLERS.index(controller)]
            )
            out += [(self, controller, child) for child in root.spawn(count)]
        return out


def make_controller(name: str, grid: Grid, sensor: Sensor, rng: np.random.Generator,
                    lawnmower: str = "models"):
    from models.controllers import RandomWalk, lawnmower_for, onboard_lawnmower

    if name == "greedy":
        return GreedyPlanner(grid, sensor)
    if name == "random":
        return RandomWalk(grid, sensor, rng)
    if name == "lawnmower":
        planner = onboard_lawnmower(grid, sensor) if lawnmower == "onboard" else None
        return planner if planner is not None else lawnmower_for(grid, sensor, rng)
    raise ValueError(f"controller must be one of {CONTROLLERS}, got {name!r}")


_EXACT_CACHE: dict = {}


def _exact(spec: DataSpec):
    key = (spec.grid, spec.sensor, spec.r2_order, spec.se2_order)
    if key not in _EXACT_CACHE:
        grid, sensor = spec.grid_obj, spec.sensor_obj
        _EXACT_CACHE[key] = (
            grid, sensor, ExactMaps(grid, sensor),
            basis_for(grid, sensor, spec.r2_order, spec.se2_order),
        )
    return _EXACT_CACHE[key]


def record(belief: np.ndarray, maps: ExactMaps, basis, modality: str, order: int) -> dict:
    """The training record of one belief: maps and coefficients per metric."""
    out = {}
    for metric in metrics_for(modality):
        phi = maps.distribution(belief, metric)
        coef = basis.coefficients(phi)
        if modality == "fov":
            coef = half_coefficients(coef, order).astype(np.complex64)
        else:
            coef = coef.astype(np.float32)
        out[f"map_{metric}"] = phi.astype(np.float32)
        out[f"coef_{metric}"] = coef
    return out


def run_one(job) -> dict[str, np.ndarray]:
    """One search; arrays with a leading ``steps`` axis."""
    spec, controller, seq = job
    grid, sensor, maps, basis = _exact(spec)
    rng = np.random.default_rng(seq)
    target = tuple(rng.uniform(0.0, grid.size_m, 2))
    start = random_start(grid, rng)
    planner = make_controller(controller, grid, sensor, rng, spec.lawnmower)
    rows: list[dict] = []

    def on_step(k, filt, pose):
        b = filt.belief
        rows.append({"belief": b.astype(np.float32), **record(b, maps, basis, spec.modality,
                                                                 spec.se2_order)})

    simulate_search(grid, sensor, planner, target, start, spec.steps, rng, on_step=on_step)
    return {k: np.stack([r[k] for r in rows]) for k in rows[0]}


def data_dir() -> Path:
    env = os.environ.get("ONBOARD_DATA_DIR")
    if env:
        return Path(env)
    root = Path(__file__).resolve().parent.parent
    if (root / "pyproject.toml").is_file():
        return root / "data"
    return Path.home() / ".cache" / "onboard" / "data"


def generate(spec: DataSpec, workers: int = 2, progress: bool = True) -> dict[str, np.ndarray]:
    """Run every search of ``spec``; arrays with a leading ``searches x steps`` axis, in order."""
    from tqdm import tqdm

    jobs = spec.jobs()
    bar = tqdm(total=len(jobs), desc=f"searches {spec.modality}", unit="search",
               disable=not progress)
    results = []
    if workers <= 1:
        for job in jobs:
            results.append(run_one(job))
            bar.update()
    else:
        # Fresh interpreters with one BLAS thread each: forked workers would inherit the
        # parent's thread pools and oversubscribe the cores many times over.
        for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
            os.environ.setdefault(var, "1")
        ctx = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
            for r in pool.map(run_one, jobs, chunksize=4):
                results.append(r)
                bar.update()
    bar.close()
    out = {k: np.concatenate([r[k] for r in results]) for k in results[0]}
    out["search"] = np.repeat(np.arange(len(jobs)), spec.steps).astype(np.int32)
    out["controller"] = np.repeat(
        [CONTROLLERS.index(c) for _, c, _ in jobs], spec.steps
    ).astype(np.int8)
    return out


def _cached(folder: Path) -> dict[str, np.ndarray] | None:
    """A cached data set (memory-mapped arrays), or None; ``spec.json`` is written last, so a
    folder without it is an interrupted write."""
    if not (folder / "spec.json").is_file():
        return None
    return {p.stem: np.load(p, mmap_mode="r") for p in sorted(folder.glob("*.npy"))}


def _store(folder: Path, data: dict[str, np.ndarray], spec_text: str) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    for k, v in data.items():
        np.save(folder / f"{k}.npy", v)
    (folder / "spec.json").write_text(spec_text)


def load_or_generate(spec: DataSpec, workers: int = 2, progress: bool = True,
                     cache: bool = True) -> dict[str, np.ndarray]:
    """The data set of ``spec`` from the cache (memory-mapped), generating it if absent.

    A set generated here comes back memory-mapped from the cache it was just stored in, like
    a cached one, not as the arrays in memory: an FOV training set's maps alone take 5 GB,
    and a fresh FOV coefficient run that kept them beside its prepared KL targets went past
    the 24 GB of the development machine (killed for memory) where the same run on the
    cached data peaks at 16 GB."""
    folder = data_dir() / spec.key()
    if cache and (hit := _cached(folder)) is not None:
        return hit
    data = generate(spec, workers=workers, progress=progress)
    if not cache:
        return data
    _store(folder, data, json.dumps(asdict(spec), indent=1, default=str))
    del data
    return _cached(folder)


# Mixtures: beliefs concentrated on one cell *early*, the rest of their mass still spread as
# in the first steps of a search (a vehicle that starts close to the emitter). Searches rarely
# make them (1 of the 2 000 greedy evaluation beliefs, which alone held a third of the Fisher
# coefficient network's error), so they are made from the training searches' early beliefs.
MIXTURE_VERSION = 1
MIXTURE_MAX_STEP = 5  # source beliefs: steps 0-5 of a search
MIXTURE_LOG10_REST = (-4.0, -0.5)  # the mass left outside the peak, log-uniform


def mixture_beliefs(sources: np.ndarray, count: int,
                    rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """``count`` beliefs ``(1 - e) delta_p + e b`` (float64, each summing to one) and the
    index of each one's ``b``: ``b`` one of ``sources`` (N, n, n) drawn uniformly, the peak
    cell ``p`` drawn from ``b`` itself (where the emitter would be), and ``e`` log-uniform
    over ``MIXTURE_LOG10_REST``."""
    n = sources.shape[-1]
    pick = rng.integers(0, len(sources), count)
    rest = 10.0 ** rng.uniform(*MIXTURE_LOG10_REST, count)
    out = np.empty((count, n, n))
    for k, (i, e) in enumerate(zip(pick, rest, strict=True)):
        b = np.asarray(sources[i], dtype=np.float64).ravel()
        b = b / b.sum()
        cell = rng.choice(b.size, p=b)
        mix = e * b
        mix[cell] += 1.0 - e
        out[k] = mix.reshape(n, n)
    return out, pick


def load_or_make_mixtures(spec: DataSpec, data: dict, rows: np.ndarray, count: int,
                          seed: int, progress: bool = True,
                          cache: bool = True) -> dict[str, np.ndarray]:
    """``count`` mixture beliefs (``mixture_beliefs``) from the early beliefs among ``rows`` of
    ``data`` (the data set of ``spec``; pass training rows only), with their exact maps and
    coefficients as ``generate`` records them; cached beside the searches, keyed by the source
    data set, the rows, the count and the seed. ``search`` numbers each mixture on its own
    (``-1 - k``, apart from every search) and ``controller`` is the source belief's."""
    from tqdm import tqdm

    rows = np.asarray(rows)
    steps = np.arange(len(data["search"])) % spec.steps
    early = rows[steps[rows] <= MIXTURE_MAX_STEP]
    blob = json.dumps({"v": MIXTURE_VERSION, "source": spec.key(), "count": int(count),
                       "seed": int(seed), "rest": MIXTURE_LOG10_REST,
                       "max_step": MIXTURE_MAX_STEP,
                       "rows": hashlib.sha256(early.astype(np.int64).tobytes()).hexdigest()})
    key = f"{spec.modality}_mixtures_{count}_{hashlib.sha256(blob.encode()).hexdigest()[:12]}"
    folder = data_dir() / key
    if cache and (hit := _cached(folder)) is not None:
        return hit
    rng = np.random.default_rng(np.random.SeedSequence([seed, 11]))
    pick = np.sort(rng.choice(early, min(len(early), 4 * count), replace=False))
    beliefs, source = mixture_beliefs(np.asarray(data["belief"][pick]), count, rng)
    grid, sensor, maps, basis = _exact(spec)
    out_rows = []
    for b in tqdm(beliefs, desc=f"mixtures {spec.modality}", unit="belief",
                  disable=not progress):
        out_rows.append({"belief": b.astype(np.float32),
                         **record(b, maps, basis, spec.modality, spec.se2_order)})
    out = {k: np.stack([r[k] for r in out_rows]) for k in out_rows[0]}
    out["search"] = (-1 - np.arange(count)).astype(np.int32)
    out["controller"] = np.asarray(data["controller"])[pick][source].astype(np.int8)
    if not cache:
        return out
    _store(folder, out, blob)
    del out
    return _cached(folder)  # memory-mapped, as ``load_or_generate`` returns a fresh set
