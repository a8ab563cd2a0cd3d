"""A trained metric–gain pair as one object: network, weights, key and hash.

:class:`TrainedPair` reads and writes the files ``python -m ccm_casadi.run``
keeps in a report folder:

``weights.npz``
    ``weights`` (the flat vector θ), ``key`` (the design key the pair was
    trained for), ``weights_sha256`` (:func:`~ccm_casadi.storage.weights_digest`
    of both), ``sizes`` and ``m_floor`` of the network; :meth:`TrainedPair.save`
    adds the normalisation boxes ``x_box`` and ``r_box``, so that a pair it
    wrote loads without the model; ``plant_points`` and ``plant_successors``
    (:meth:`~ccm_casadi.model.Model.fingerprint`) when the plant is known, so
    that the pair is not loaded for another plant of the same sizes.
``metric.casadi``
    The CasADi Function ``(x, r) -> (M, K)`` (``casadi.Function.load``).
``training_log.json``
    The training log (optional).
``verification.json``
    The verified certificate (optional), kept as the dict it holds.

Every file is written atomically (a reader sees the old file or the new one);
:meth:`TrainedPair.load` refuses, with :class:`~ccm_casadi.errors.CacheError`,
weights that are not finite, of the wrong size for the network, or that do
not match the SHA-256 stored with their key, and, given the model, a pair
saved for another plant or other boxes.
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np

from . import storage
from .errors import CacheError
from .model import Model
from .network import MetricNetwork

__all__ = ["TrainedPair", "check_plant", "plant_arrays"]


@dataclass(frozen=True)
class TrainedPair:
    """A trained pair: the network's architecture and its weights.

    Parameters
    ----------
    network : MetricNetwork
        Architecture (sizes, normalisation boxes, ``m_floor``).
    weights : numpy.ndarray, shape (network.n_weights,)
        The flat weights θ.
    key : str
        The design key the pair was trained for (``run.design_key``); any
        string for a pair trained by hand.
    weights_sha256 : str
        SHA-256 binding ``weights`` to ``key``; computed when left empty.
    training_log : dict or None
        The training log, if any.
    certificate : dict or None
        The verified certificate (the content of ``verification.json``), if any.

    Raises
    ------
    CacheError
        If the weights do not fit the network, are not finite, or do not
        match a given ``weights_sha256``.
    """

    network: MetricNetwork
    weights: np.ndarray
    key: str
    weights_sha256: str = ""
    training_log: dict | None = None
    certificate: dict | None = None

    def __post_init__(self):
        w = np.asarray(self.weights, dtype=float).reshape(-1)
        if w.shape != (self.network.n_weights,):
            raise CacheError(f"{w.size} weights, but the network {self.network.sizes} has "
                             f"{self.network.n_weights}")
        if not np.all(np.isfinite(w)):
            raise CacheError("the weights are not finite")
        digest = storage.weights_digest(w, str(self.key))
        if self.weights_sha256 and self.weights_sha256 != digest:
            raise CacheError("the weights do not match the SHA-256 stored with their key "
                             "(edited or corrupt)")
        object.__setattr__(self, "weights", w)
        object.__setattr__(self, "key", str(self.key))
        object.__setattr__(self, "weights_sha256", digest)

    def metric_function(self) -> ca.Function:
        """The pair as a CasADi Function ``(x, r) -> (M, K)``.

        Returns
        -------
        casadi.Function
            Inputs ``x`` (n×1), ``r`` (l×1); outputs ``M`` (n×n), ``K`` (m×n).
        """
        return self.network.casadi_function(self.weights)

    def save(self, directory, model: Model | None = None) -> Path:
        """Write the pair's files into ``directory`` (created if missing), atomically.

        Parameters
        ----------
        directory : str or Path
            The folder.
        model : Model, optional
            The plant the pair was trained for; its fingerprint is saved, and
            :meth:`load` with another plant refuses the pair.

        Returns
        -------
        Path
            The folder.
        """
        folder = Path(directory)
        folder.mkdir(parents=True, exist_ok=True)
        net = self.network
        plant = {} if model is None else plant_arrays(model)
        storage.write_npz(folder / "weights.npz", weights=self.weights, key=np.array(self.key),
                          weights_sha256=np.array(self.weights_sha256),
                          sizes=np.array(net.sizes), m_floor=np.array(net.m_floor),
                          x_box=np.asarray(net.x_box, float), r_box=np.asarray(net.r_box, float),
                          **plant)
        _save_function(self.metric_function(), folder / "metric.casadi")
        if self.training_log is not None:
            storage.write_json(folder / "training_log.json", self.training_log)
        if self.certificate is not None:
            storage.write_json(folder / "verification.json", self.certificate)
        return folder

    @classmethod
    def load(cls, directory, model: Model | None = None) -> TrainedPair:
        """Read a pair written by :meth:`save` or by ``python -m ccm_casadi.run``.

        Parameters
        ----------
        directory : str or Path
            The folder holding ``weights.npz`` (and optionally
            ``training_log.json`` and ``verification.json``).
        model : Model, optional
            The plant; gives the network's normalisation boxes. Needed for a
            folder written by ``run`` (its ``weights.npz`` has no boxes);
            checked, when given, against the saved sizes, boxes and plant
            fingerprint (:func:`check_plant`).

        Returns
        -------
        TrainedPair

        Raises
        ------
        CacheError
            If a file is unreadable, the pair does not fit the model (sizes,
            boxes, or another plant of the same sizes), the weights are not
            finite or their SHA-256 does not match.
        """
        folder = Path(directory)
        path = folder / "weights.npz"
        z = storage.read_npz(path, {"weights": "f", "key": "U", "sizes": "iu", "m_floor": "f"})
        network = _network(z, model, path)
        optional = {}
        for name, attr in (("training_log.json", "training_log"),
                           ("verification.json", "certificate")):
            if (folder / name).is_file():
                optional[attr] = storage.read_json(folder / name)
        try:
            return cls(network, z["weights"], str(z["key"]),
                       str(z["weights_sha256"]) if "weights_sha256" in z else "", **optional)
        except CacheError as exc:
            raise CacheError(f"{path}: {exc}") from None


def _network(z: dict, model: Model | None, path: Path) -> MetricNetwork:
    """The network of a saved pair: its sizes, ``m_floor`` and boxes (saved or the model's)."""
    sizes = [int(v) for v in np.asarray(z["sizes"]).reshape(-1)]
    if len(sizes) < 2:
        raise CacheError(f"{path}: sizes {sizes} are not a network's layer widths")
    if model is not None:
        network = MetricNetwork.for_model(model, sizes[1:-1], float(z["m_floor"]))
        if network.sizes != sizes:
            raise CacheError(f"{path}: the pair's network {sizes} does not fit the model "
                             f"{model.name} (expected input {model.n + model.l} and output "
                             f"{network.sizes[-1]})")
        check_plant(z, model, path)
        return network
    if "x_box" not in z or "r_box" not in z:
        raise CacheError(f"{path} has no normalisation boxes: pass the model to "
                         "TrainedPair.load(directory, model)")
    x_box, r_box = np.asarray(z["x_box"], float), np.asarray(z["r_box"], float)
    n, l = x_box.shape[0], r_box.shape[0]
    n_out = sizes[-1] - n * (n + 1) // 2
    if n + l != sizes[0] or n_out <= 0 or n_out % n:
        raise CacheError(f"{path}: boxes of {n} states and {l} parameters do not fit the "
                         f"network {sizes}")
    return MetricNetwork(n, n_out // n, l, x_box, r_box, sizes[1:-1], float(z["m_floor"]))


def plant_arrays(model: Model) -> dict:
    """The arrays of ``weights.npz`` that identify the plant (:func:`check_plant`).

    Parameters
    ----------
    model : Model
        The plant the pair was trained for.

    Returns
    -------
    dict
        ``plant_points`` and ``plant_successors``
        (:meth:`~ccm_casadi.model.Model.fingerprint`).
    """
    points, successors = model.fingerprint()
    return {"plant_points": points, "plant_successors": successors}


def check_plant(saved: dict, model: Model, path) -> None:
    """Refuse a saved pair whose boxes or plant fingerprint are not ``model``'s.

    Pairs saved before the fingerprint existed, or by hand without the model,
    have none and pass on their sizes alone.

    Parameters
    ----------
    saved : dict
        The arrays of a ``weights.npz`` (:func:`~ccm_casadi.storage.read_npz`).
    model : Model
        The plant the pair is about to be used with.
    path : str or Path
        The file, for the message.

    Raises
    ------
    CacheError
        If the saved normalisation boxes differ from the model's state and
        parameter boxes, or the model does not give the saved successors at
        the saved points.
    """
    for name, box in (("x_box", model.state_box), ("r_box", model.parameter_box)):
        if name in saved and not (np.shape(saved[name]) == box.shape
                                  and np.asarray(saved[name]).dtype.kind in "fiu"
                                  and np.array_equal(np.asarray(saved[name], float), box)):
            raise CacheError(f"{path}: the pair was trained on the box {name} = "
                             f"{np.asarray(saved[name]).tolist()}, not model {model.name!r}'s "
                             f"{box.tolist()}")
    if "plant_points" in saved and "plant_successors" in saved:
        if any(np.asarray(saved[k]).dtype.kind not in "fiu"
               for k in ("plant_points", "plant_successors")):
            raise CacheError(f"{path}: plant_points and plant_successors must be numbers")
        where = model.fingerprint_mismatch(saved["plant_points"], saved["plant_successors"])
        if where:
            raise CacheError(f"{path}: the pair was trained for another plant than model "
                             f"{model.name!r}: {where}")


def _save_function(function: ca.Function, path: Path) -> None:
    """``function.save(path)`` atomically (into a temporary name, then renamed)."""
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".part", dir=path.parent)
    os.close(fd)
    try:
        function.save(tmp)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
