"""Map providers: one interface, exact or network maps, so planners do not know which they get.

A provider turns a belief (n, n) into the information map as a distribution over sensor
states ((n, n) for bearing and RSSI, (n, n, H) for FOV) and the Fourier coefficients of that map
(R^2 cosine ``(K+1, K+1)`` for bearing and RSSI, SE(2) complex ``(2K+1, 2K+1, K)`` for FOV).
The RSSI sensor has no networks: its maps are always exact (``mapper_for`` says so).

A belief may also come as an ``OpenBelief`` (the filter's outside and absent hypotheses
beside the cells). The FOV map is then the exact map over every hypothesis
(``onboard.infomaps.open_world``) while those hypotheses hold ``OPEN_WORLD_MIN`` or more; the
networks were trained on cells alone, so a network provider computes that map exactly too. Below
it, and for the other sensors, the maps are of the cells.
"""

from __future__ import annotations

import logging
from typing import Protocol

import numpy as np

from onboard.belief import OpenBelief, field_cells
from onboard.fourier import CosineBasis, Se2Basis
from onboard.geometry import Grid
from onboard.infomaps import ExactMaps, as_distribution
from onboard.infomaps.open_world import FovOpenWorldInformation
from onboard.sensors import Sensor

log = logging.getLogger(__name__)

# The probability outside the field (outside points and no emitter together) from which a FOV
# map is of every hypothesis, not of the cells alone.
OPEN_WORLD_MIN = 1e-3


def basis_for(grid: Grid, sensor: Sensor, r2_order: int = 5, se2_order: int = 17):
    """The Fourier basis of a modality: cosine on R^2 for bearing and RSSI (the headingless
    sensors), SE(2) for FOV."""
    if sensor.modality in ("bearing", "rssi"):
        return CosineBasis(grid, r2_order)
    return Se2Basis(grid, se2_order)


class MapProvider(Protocol):
    name: str
    grid: Grid
    sensor: Sensor
    metric: str
    basis: CosineBasis | Se2Basis

    def map(self, belief: np.ndarray) -> np.ndarray: ...

    def coefficients(self, belief: np.ndarray) -> np.ndarray: ...


class ExactMapper:
    """Exact maps (FFT offset correlation) and the exact coefficients of those maps."""

    name = "exact"

    def __init__(self, grid: Grid, sensor: Sensor, metric: str, basis=None):
        self.grid = grid
        self.sensor = sensor
        self.metric = metric
        self._maps = ExactMaps(grid, sensor)
        if not self._maps.supports(metric):
            raise ValueError(
                f"metric {metric!r} is not defined for the {sensor.modality} sensor "
                "(Fisher information needs the bearing sensor)"
            )
        self.basis = basis if basis is not None else basis_for(grid, sensor)
        self._open: dict = {}  # open-world maps by outside geometry

    def open_world(self, belief) -> bool:
        """Whether ``belief``'s map is the map over every hypothesis (module docstring)."""
        return (isinstance(belief, OpenBelief) and self.sensor.modality == "fov"
                and self.metric == "mutual" and belief.open_mass >= OPEN_WORLD_MIN)

    def map(self, belief) -> np.ndarray:
        if self.open_world(belief):
            return as_distribution(self._open_world_map(belief))
        return self._maps.distribution(field_cells(belief), self.metric)

    def coefficients(self, belief) -> np.ndarray:
        return self.basis.coefficients(self.map(belief))

    def _open_world_map(self, belief: OpenBelief) -> np.ndarray:
        key = (belief.outside_north_m.tobytes(), belief.outside_east_m.tobytes())
        if key not in self._open:
            self._open = {key: FovOpenWorldInformation(self.grid, self.sensor,
                                                       belief.outside_north_m,
                                                       belief.outside_east_m)}  # fmt: skip
        return self._open[key](belief.cells * belief.p_field, belief.outside, belief.p_absent)


# Where NetworkMapper's coefficients come from, per modality: the coefficient network, or the
# map network's output projected on the basis (exact, 2 ms for SE(2)). The coefficient
# networks are closer to the exact coefficients than the projections (FOV D(phi~ || phi~_nn)
# 0.0082 against 0.023), cheaper, and fly at least as well (`onboard evaluate-search`).
NETWORK_COEFFICIENTS = {"bearing": "network", "fov": "network"}



class NetworkMapper:
    """Network maps and coefficients from network packages (``onboard.inference``; the shipped
    ones in ``onboard/networks/`` unless ``folder`` names another).

    ``coefficients="network"`` runs the coefficient network; ``"projected"`` projects the map
    network's output on the basis (``basis.coefficients(map)``); default per modality from
    ``NETWORK_COEFFICIENTS``. ``symmetry="d4"`` averages each network over the field's eight
    rotations and reflections, ``"none"`` runs it once (the service takes it from
    ``maps.symmetry``).

    Loading refuses a package whose grid, sensor parameters, metric or Fourier order differ
    from the ones given (``NetworkMismatch``, a ``ValueError``, naming every field); a missing
    package raises ``FileNotFoundError``. Each graph runs on one thread (ONNX Runtime).

    A network output that is not finite on some belief (``NonFiniteOutput``) is never passed
    on: that belief's map or coefficients are computed exactly instead, counted in
    ``fallbacks`` and logged.
    """

    name = "network"

    def __init__(self, grid: Grid, sensor: Sensor, metric: str, basis=None,
                 folder=None, coefficients: str | None = None, symmetry: str = "d4"):
        from onboard.inference import GraphNetwork, NonFiniteOutput, network_path

        if sensor.modality not in NETWORK_COEFFICIENTS:
            raise ValueError(f"there are no map networks for the {sensor.modality} sensor "
                             "(its exact maps need none)")
        if metric == "fisher" and sensor.modality != "bearing":
            raise ValueError(
                f"metric {metric!r} is not defined for the {sensor.modality} sensor "
                "(Fisher information needs the bearing sensor)"
            )
        self.grid = grid
        self.sensor = sensor
        self.metric = metric
        self.basis = basis if basis is not None else basis_for(grid, sensor)
        order = self.basis.order
        m, k = sensor.modality, metric
        self.symmetry = symmetry
        self._map = GraphNetwork(network_path(m, k, "map", folder), grid, sensor, k, order,
                                 symmetry)
        self.coefficient_source = coefficients or NETWORK_COEFFICIENTS[m]
        if self.coefficient_source not in ("network", "projected"):
            raise ValueError("coefficients must be 'network' or 'projected', got "
                             f"{self.coefficient_source!r}")
        self._non_finite = NonFiniteOutput
        self.fallbacks = 0  # beliefs computed exactly because a network's output was not
        self._exact: ExactMapper | None = None  # finite, and open-world FOV maps
        self._coef = None  # the coefficient network, loaded only when it is used
        if self.coefficient_source == "network":
            self._coef = GraphNetwork(network_path(m, k, "coef", folder), grid, sensor, k,
                                      order, symmetry)
        log.info("%s / %s networks: %s", m, k, ", ".join(
            net.source for net in (self._map, self._coef) if net is not None))

    def map(self, belief) -> np.ndarray:
        if self.exact.open_world(belief):
            return self.exact.map(belief)
        cells = field_cells(belief)
        try:
            return self._map.map(cells)
        except self._non_finite as err:
            return self._exact_fallback(err).map(cells)

    def coefficients(self, belief) -> np.ndarray:
        if self.exact.open_world(belief):
            return self.exact.coefficients(belief)
        cells = field_cells(belief)
        try:
            if self.coefficient_source == "projected":
                return self.basis.coefficients(self._map.map(cells))
            return self._coef.coefficients(cells)
        except self._non_finite as err:
            return self._exact_fallback(err).coefficients(cells)

    @property
    def exact(self) -> ExactMapper:
        """The exact provider beside the networks (made when first needed)."""
        if self._exact is None:
            self._exact = ExactMapper(self.grid, self.sensor, self.metric, self.basis)
        return self._exact

    def _exact_fallback(self, err: Exception) -> ExactMapper:
        self.fallbacks += 1
        log.warning("%s; using the exact computation for this belief (%d so far)", err,
                    self.fallbacks)
        return self.exact


def make_mapper(method: str, grid: Grid, sensor: Sensor, metric: str, basis=None,
                symmetry: str = "d4", folder=None) -> MapProvider:
    """``"exact"`` -> ``ExactMapper``; ``"network"`` -> ``NetworkMapper`` on the packages in
    ``folder`` (default: the shipped ones; ``symmetry`` as there; exact maps are symmetric
    already)."""
    if method == "exact":
        return ExactMapper(grid, sensor, metric, basis)
    if method == "network":
        return NetworkMapper(grid, sensor, metric, basis, folder=folder or None,
                             symmetry=symmetry)
    raise ValueError(f"map method must be 'exact' or 'network', got {method!r}")


def mapper_for(config, method: str | None = None, modality: str | None = None,
               metric: str | None = None, symmetry: str | None = None,
               fallback: bool = False) -> MapProvider:
    """The map provider a configuration describes (``maps.*``, grid, sensor, Fourier orders),
    each of method, modality, metric and symmetry overridable. ``fallback``: network maps
    that cannot load (missing or mismatched packages) give exact maps, with a warning. A
    modality without networks (RSSI) gets exact maps whatever the method, logged as such."""
    grid, sensor = config.grid_geometry, config.sensor_for(modality)
    metric = metric or config.maps.metric
    basis = basis_for(grid, sensor, config.fourier.r2_order, config.fourier.se2_order)
    method = method or config.maps.provider
    if method == "network" and sensor.modality not in NETWORK_COEFFICIENTS:
        log.info("%s sensor: exact maps (no network is needed: they take a few ms)",
                 sensor.modality)
        return ExactMapper(grid, sensor, metric, basis)
    try:
        return make_mapper(method, grid, sensor, metric, basis,
                           symmetry=symmetry or config.maps.symmetry,
                           folder=config.maps.networks_dir)  # fmt: skip
    except (ValueError, FileNotFoundError, OSError, RuntimeError) as e:
        if not (fallback and method == "network"):
            raise
        log.warning("network maps unusable (%s); using exact maps", e)
        return ExactMapper(grid, sensor, metric, basis)

