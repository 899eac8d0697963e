"""H5MD 1.1 trajectories and atomic checkpoints.

:class:`H5MDWriter` writes H5MD 1.1 (https://www.nongnu.org/h5md/h5md.html): ``/particles/<group>``
(fixed N, masked) with time series position [m], velocity [m s-1], charge [C], species, counts,
temperature [K], gas_temperature [K], vib_energy [J], h [m], alive, and optional driver data;
``/observables/<name>``; ``/parameters`` (the resolved scene TOML, species, run info); the PRNG
key per frame under ``/jaxspark``. Every value dataset with a dimension carries its SI ``unit``.
Each frame writes the values, then the shared step/time, then flushes: a reader (even after the
writer is killed with SIGKILL) sees every flushed frame, and :func:`read_h5md` counts only
complete frames. Checkpoints (:func:`save_checkpoint`) are small HDF5 files written atomically
(temporary file, fsync, ``os.replace``, fsync of the directory).

The full file layout: docs/internals/io.md.
"""

from __future__ import annotations

import getpass
import json
import os
import tempfile
import uuid
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, NamedTuple, Optional, Sequence

import h5py
import numpy as np

from typing import TYPE_CHECKING

from .geometry import check_geometry, spatial_dim

if TYPE_CHECKING:  # jaxspark.state imports JAX; reading a file needs only h5py and numpy
    from .state import State

__all__ = [
    "H5MD_VERSION",
    "DEFAULT_OBSERVABLE_UNITS",
    "DEFAULT_PARTICLE_UNITS",
    "H5MDWriter",
    "h5md_unit",
    "TimeSeries",
    "Trajectory",
    "read_h5md",
    "read_state",
    "save_checkpoint",
    "load_checkpoint",
    "Checkpoint",
    "checkpoint_path",
    "resume",
    "Resume",
]

H5MD_VERSION = (1, 1)

#: units of observables the step / diagnostics modules are expected to record (SI).
DEFAULT_OBSERVABLE_UNITS: dict[str, str] = {
    "time": "s",
    "dt": "s",
    "power_field": "W",
    "power_loss": "W",
    "power": "W",
    "total_power": "W",
    "energy_kinetic": "J",
    "kinetic_energy": "J",
    "field_energy": "J",
    "energy_field": "J",
    "thermal_energy": "J",
    "vib_energy": "J",
    "mean_speed": "m s-1",
    "mean_velocity": "m s-1",
    "max_speed": "m s-1",
    "total_charge": "C",
    "charge_created": "C",
    "charge_destroyed": "C",
    "charge_outflow": "C",
    "current": "A",
    "n_alive": "1",
    "wall_time": "s",
}

# State field -> (H5MD element name, unit in 3d/axisym, unit in 2d, dtype kind).
# unit None: no unit attribute (an index or a flag).
_ELEMENTS: tuple[tuple[str, str, Optional[str], Optional[str]], ...] = (
    ("positions", "position", "m", "m"),
    ("velocities", "velocity", "m s-1", "m s-1"),
    ("species", "species", None, None),
    ("counts", "counts", "1", "m-1"),
    ("temperature", "temperature", "K", "K"),
    ("gas_temperature", "gas_temperature", "K", "K"),
    ("vib_energy", "vib_energy", "J", "J m-1"),
    ("h", "h", "m", "m"),
    ("alive", "alive", None, None),
)
_FIELD_OF_ELEMENT = {el: f for f, el, _, _ in _ELEMENTS}

#: units of extra per-particle elements a driver may add (``append(..., extra=...)``)
DEFAULT_PARTICLE_UNITS: dict[str, str] = {
    "field": "V m-1",
    "potential": "V",
    "density": "m-3",
    "volume": "m3",
    "power": "W",
}


def h5md_unit(unit: Optional[str]) -> Optional[str]:
    """Normalise a unit string to the H5MD form ("m/s" -> "m s-1", "m^2/(V s)" ->
    "m2 V-1 s-1"); None or "" (dimensionless, no attribute) -> None."""
    if unit is None:
        return None
    u = str(unit).strip()
    if not u:
        return None
    if "/" not in u and "^" not in u and "*" not in u:
        return u
    num, _, den = u.partition("/")

    def factors(text: str, sign: int) -> list[str]:
        out = []
        for tok in text.replace("(", " ").replace(")", " ").replace("*", " ").split():
            base, _, exp = tok.partition("^")
            if not exp:
                i = len(base)
                while i > 0 and (base[i - 1].isdigit() or base[i - 1] == "-"):
                    i -= 1
                base, exp = base[:i] or base, base[i:] if i > 0 else ""
            e = int(exp) if exp else 1
            e *= sign
            if base == "1":
                continue
            out.append(base if e == 1 else f"{base}{e}")
        return out

    parts = factors(num, 1) + (factors(den, -1) if den else [])
    return " ".join(parts) if parts else "1"


def _str_attr(s: str) -> np.bytes_:
    """Fixed-length UTF-8 string (what H5MD readers expect for attributes)."""
    return np.bytes_(str(s).encode("utf-8"))


def _str_array(strings: Sequence[str]) -> np.ndarray:
    enc = [str(s).encode("utf-8") for s in strings]
    width = max([len(e) for e in enc] + [1])
    return np.array(enc, dtype=f"S{width}")


def _decode(x: Any) -> Any:
    if isinstance(x, bytes):
        return x.decode("utf-8")
    if isinstance(x, np.ndarray) and x.dtype.kind in "SO":
        return [_decode(v) for v in x.tolist()]
    if isinstance(x, np.generic):
        return x.item()
    return x


def _key_to_numpy(key) -> tuple[np.ndarray, Optional[str]]:
    """(raw uint32 key data, impl name or None for a legacy uint32 key)."""
    import jax

    if hasattr(key, "dtype") and jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key):
        impl = str(jax.random.key_impl(key))
        return np.asarray(jax.random.key_data(key)), impl
    return np.asarray(key), None


def _key_from_numpy(data: np.ndarray, impl: Optional[str]):
    import jax
    import jax.numpy as jnp

    if impl:
        return jax.random.wrap_key_data(jnp.asarray(data), impl=impl)
    return jnp.asarray(data, dtype=data.dtype)


# =============================================================================================
# Writer
# =============================================================================================

class H5MDWriter:
    """Append frames of a :class:`jaxspark.state.State` (and observables) to an H5MD 1.1 file.

    ``H5MDWriter(path, *, n_particles, geometry, species_names=(), charge_numbers=None,
    group="all", scene_toml="", author=None, author_email=None, creator="jaxspark",
    creator_version=None, box_edges=None, domain=None, observable_units=None)`` creates (truncates) ``path``.
    ``domain`` ((lo, hi) per coordinate, m) is stored in /parameters/domain and gives the box
    edges. ``charge_numbers`` (one per species, in units of e) adds the ``charge`` element
    Q_k = e z_{s_k} counts_k (0 for dead particles). Use as a context manager or call close().
    Reopen an existing file for appending with :meth:`H5MDWriter.reopen`.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        n_particles: int,
        geometry: str,
        species_names: Sequence[str] = (),
        charge_numbers: Optional[Sequence[float]] = None,
        group: str = "all",
        scene_toml: str = "",
        author: Optional[str] = None,
        author_email: Optional[str] = None,
        creator: str = "jaxspark",
        creator_version: Optional[str] = None,
        box_edges: Optional[Sequence[float]] = None,
        domain: Optional[Sequence[Sequence[float]]] = None,
        observable_units: Optional[Mapping[str, str]] = None,
        _file: Optional[h5py.File] = None,
    ):
        check_geometry(geometry)
        if isinstance(n_particles, bool) or not isinstance(n_particles, (int, np.integer)) \
                or n_particles < 1:
            raise ValueError(f"n_particles: expected an integer >= 1, got {n_particles!r}")
        if not isinstance(group, str) or not group or "/" in group:
            raise ValueError(f"group: expected a non-empty name without '/', got {group!r}")
        if not isinstance(scene_toml, str):
            raise ValueError(f"scene_toml: expected a str (TOML text), got {type(scene_toml).__name__}")
        self.path = os.fspath(path)
        self.n_particles = int(n_particles)
        self.geometry = geometry
        self.dim = spatial_dim(geometry)
        self.group = group
        self.species_names = tuple(str(s) for s in species_names)
        self.charge_numbers = None if charge_numbers is None else np.asarray(
            charge_numbers, dtype=np.float64)
        if self.charge_numbers is not None:
            if self.charge_numbers.ndim != 1 or self.charge_numbers.size == 0:
                raise ValueError(
                    f"charge_numbers: expected a 1-D sequence (one per species), got "
                    f"shape {self.charge_numbers.shape}")
            if self.species_names and len(self.species_names) != self.charge_numbers.size:
                raise ValueError(
                    f"charge_numbers: {self.charge_numbers.size} values for "
                    f"{len(self.species_names)} species {list(self.species_names)}")
        self.observable_units = dict(DEFAULT_OBSERVABLE_UNITS)
        self.observable_units.update(observable_units or {})
        self._obs: dict[str, h5py.Dataset] = {}
        self._obs_clock: dict[str, int] = {}
        self._clocks: dict[int, tuple[h5py.Dataset, h5py.Dataset, frozenset]] = {}
        self._elements: dict[str, h5py.Dataset] = {}
        self._extra_units: dict[str, Optional[str]] = {}
        self._frame_step: Optional[h5py.Dataset] = None
        self._frame_time: Optional[h5py.Dataset] = None
        self._key_value: Optional[h5py.Dataset] = None
        if _file is not None:
            self._f = _file
            self._attach_existing()
            return
        from ._version import __version__

        self._f = h5py.File(self.path, "w")
        f = self._f
        h5md = f.create_group("h5md")
        h5md.attrs["version"] = np.asarray(H5MD_VERSION, dtype=np.int32)
        au = h5md.create_group("author")
        if author is None:
            try:
                author = getpass.getuser()
            except Exception:  # noqa: BLE001 - no user database in some containers
                author = "unknown"
        au.attrs["name"] = _str_attr(author)
        if author_email:
            au.attrs["email"] = _str_attr(author_email)
        cr = h5md.create_group("creator")
        cr.attrs["name"] = _str_attr(creator)
        cr.attrs["version"] = _str_attr(creator_version or __version__)

        pg = f.create_group("particles").create_group(group)
        box = pg.create_group("box")
        box.attrs["dimension"] = np.int32(self.dim)
        box.attrs["boundary"] = _str_array(["none"] * self.dim)
        dom = None
        if domain is not None:
            dom = np.asarray(domain, dtype=np.float64)
            if dom.shape != (self.dim, 2) or not np.all(dom[:, 1] > dom[:, 0]):
                raise ValueError(f"domain: expected {self.dim} (lo, hi) pairs with lo < hi, "
                                 f"got {np.asarray(domain).tolist()}")
            if box_edges is None:
                box_edges = dom[:, 1] - dom[:, 0]
        if box_edges is not None:
            edges = np.asarray(box_edges, dtype=np.float64)
            if edges.shape != (self.dim,):
                raise ValueError(f"box_edges: expected shape ({self.dim},), got {edges.shape}")
            ds = box.create_dataset("edges", data=edges)
            ds.attrs["unit"] = _str_attr("m")
        pg.create_dataset("id", data=np.arange(self.n_particles, dtype=np.int64))
        f.create_group("observables")

        par = f.create_group("parameters")
        par.attrs["jaxspark_version"] = _str_attr(__version__)
        par.attrs["geometry"] = _str_attr(geometry)
        par.attrs["group"] = _str_attr(group)
        par.attrs["run_id"] = _str_attr(uuid.uuid4().hex)
        par.create_dataset("scene_toml", data=_str_attr(scene_toml))
        if dom is not None:
            ds = par.create_dataset("domain", data=dom)
            ds.attrs["unit"] = _str_attr("m")
        if self.species_names:
            par.create_dataset("species_names", data=_str_array(self.species_names))
        if self.charge_numbers is not None:
            ds = par.create_dataset("charge_numbers", data=self.charge_numbers)
            ds.attrs["unit"] = _str_attr("e")
        par.create_group("run")
        f.flush()

    @property
    def run_id(self) -> Optional[str]:
        """The file's identity (a random hex id written at creation; None in older files):
        checkpoints store it so :func:`resume` can tell they belong to this file."""
        v = self._f["parameters"].attrs.get("run_id")
        return None if v is None else _decode(v)

    # -- reopening ------------------------------------------------------------------------
    @classmethod
    def reopen(cls, path: str | os.PathLike) -> "H5MDWriter":
        """Open an existing jaxspark H5MD file for appending (settings read from the file)."""
        p = os.fspath(path)
        f = h5py.File(p, "r+")
        try:
            par = f["parameters"]
            geometry = _decode(par.attrs["geometry"])
            group = _decode(par.attrs["group"])
            n = int(f[f"particles/{group}/id"].shape[0])
            names = _decode(par["species_names"][()]) if "species_names" in par else ()
            charges = par["charge_numbers"][()] if "charge_numbers" in par else None
        except KeyError as exc:
            f.close()
            raise ValueError(f"{p}: not a jaxspark H5MD file (missing {exc})") from None
        return cls(p, n_particles=n, geometry=geometry, species_names=names,
                   charge_numbers=charges, group=group, _file=f)

    def _attach_existing(self) -> None:
        f = self._f
        pg = f[f"particles/{self.group}"]
        for el, g in pg.items():
            if isinstance(g, h5py.Group) and "value" in g and "step" in g:
                self._elements[el] = g["value"]
        if "position" in pg:
            self._frame_step = pg["position/step"]
            self._frame_time = pg["position/time"]
        if "jaxspark/prng_key" in f:
            self._key_value = f["jaxspark/prng_key/value"]
        clocks: dict[Any, int] = {}
        for name, grp in f["observables"].items():
            if not isinstance(grp, h5py.Group) or "value" not in grp:
                continue
            token = h5py.h5o.get_info(grp["step"].id).addr
            cid = clocks.setdefault(token, len(clocks))
            self._obs[name] = grp["value"]
            self._obs_clock[name] = cid
            if cid not in self._clocks:
                self._clocks[cid] = (grp["step"], grp["time"], frozenset())
            s, t, names = self._clocks[cid]
            self._clocks[cid] = (s, t, names | {name})

    # -- frames ---------------------------------------------------------------------------
    @property
    def n_frames(self) -> int:
        """Number of complete frames in the file."""
        if self._frame_step is None:
            return 0
        return min([self._frame_step.shape[0], self._frame_time.shape[0]]
                   + [ds.shape[0] for ds in self._elements.values()])

    def _create_elements(self, arrays: Mapping[str, np.ndarray], key_data: np.ndarray,
                         key_impl: Optional[str]) -> None:
        pg = self._f[f"particles/{self.group}"]
        step = time = None
        for el, arr in arrays.items():
            g = pg.create_group(el)
            shape = arr.shape
            ds = g.create_dataset("value", shape=(0,) + shape, maxshape=(None,) + shape,
                                  dtype=arr.dtype, chunks=(1,) + shape)
            unit = self._unit_of(el)
            if unit is not None:
                ds.attrs["unit"] = _str_attr(unit)
            if step is None:
                step = g.create_dataset("step", shape=(0,), maxshape=(None,), dtype=np.int64,
                                        chunks=(256,))
                time = g.create_dataset("time", shape=(0,), maxshape=(None,), dtype=np.float64,
                                        chunks=(256,))
                time.attrs["unit"] = _str_attr("s")
            else:
                g["step"] = step  # hard links: one clock for every element of the group
                g["time"] = time
            self._elements[el] = ds
        self._frame_step, self._frame_time = step, time
        kg = self._f.require_group("jaxspark").create_group("prng_key")
        kg["step"] = step
        kg["time"] = time
        kshape = key_data.shape
        self._key_value = kg.create_dataset("value", shape=(0,) + kshape,
                                            maxshape=(None,) + kshape, dtype=np.uint32,
                                            chunks=(1,) + kshape)
        if key_impl is not None:
            self._key_value.attrs["impl"] = _str_attr(key_impl)

    def _unit_of(self, element: str) -> Optional[str]:
        if element in self._extra_units:
            return self._extra_units[element]
        if element == "charge":
            return {"2d": "C m-1", "1d": "C m-2"}.get(self.geometry, "C")
        for _, el, u3, u2 in _ELEMENTS:
            if el == element:
                if self.geometry == "1d" and u2 is not None and u2 != u3:
                    return u2.replace("m-1", "m-2")  # per area of a sheet
                return u2 if self.geometry == "2d" else u3
        return None

    def _state_arrays(self, state: State) -> dict[str, np.ndarray]:
        import jax

        host = jax.device_get(state)
        out: dict[str, np.ndarray] = {}
        for fld, el, _, _ in _ELEMENTS:
            arr = np.asarray(getattr(host, fld))
            if fld == "alive":
                arr = arr.astype(np.uint8)
            out[el] = arr
        if host.lineage is not None:  # (id, parent id) per slot (jaxspark.refine.track_lineage)
            out["lineage"] = np.asarray(host.lineage, dtype=np.int32)
        pos = out["position"]
        if pos.shape != (self.n_particles, self.dim):
            raise ValueError(
                f"state.positions: expected shape ({self.n_particles}, {self.dim}) for this "
                f"file ({self.geometry}), got {pos.shape}")
        if self.charge_numbers is not None:
            from .units import ELEMENTARY_CHARGE

            spc = out["species"].astype(np.int64)
            if spc.size and (spc.min() < 0 or spc.max() >= self.charge_numbers.size):
                raise ValueError(
                    f"state.species: index {int(spc.max())} out of range for "
                    f"{self.charge_numbers.size} charge numbers")
            q = ELEMENTARY_CHARGE * self.charge_numbers[spc] * out["counts"]
            out["charge"] = np.where(out["alive"].astype(bool), q, 0.0).astype(out["counts"].dtype)
        return out

    def append(self, state: State, *, observables: Optional[Mapping[str, Any]] = None,
               extra: Optional[Mapping[str, Any]] = None,
               extra_units: Optional[Mapping[str, str]] = None, flush: bool = True) -> int:
        """Append one frame (state at state.step, state.time); return its index.

        ``observables``: optional {name: value} recorded at the same step/time (one record).
        ``extra``: optional per-particle elements {name: (N, ...)} (e.g. ``field`` (N, d) V/m),
        given from the first frame on and in every frame; units from ``extra_units`` or
        DEFAULT_PARTICLE_UNITS. Values are written first, step/time last, then the file is
        flushed.
        """
        arrays = self._state_arrays(state)
        for name, value in (extra or {}).items():
            if not isinstance(name, str) or not name or "/" in name or name in arrays \
                    or name in ("box", "id", "lineage"):
                raise ValueError(f"extra: bad or reserved element name {name!r}")
            a = np.asarray(value)
            if a.ndim == 0 or a.shape[0] != self.n_particles:
                raise ValueError(f"extra: {name!r} has shape {a.shape}, expected "
                                 f"({self.n_particles}, ...)")
            arrays[name] = a.astype(np.uint8) if a.dtype == bool else a
            unit = (extra_units or {}).get(name, DEFAULT_PARTICLE_UNITS.get(name))
            if unit is not None:
                self._extra_units[name] = h5md_unit(unit)
        key_data, key_impl = _key_to_numpy(state.key)
        key_data = np.asarray(key_data, dtype=np.uint32)
        if self._frame_step is None:
            self._create_elements(arrays, key_data, key_impl)
        missing = set(self._elements) - set(arrays)
        if missing:
            raise ValueError(f"state: this file also records {sorted(missing)}; give the "
                             "same charge_numbers and extra elements in every frame")
        added = set(arrays) - set(self._elements)
        if added and self._frame_step is not None:
            raise ValueError(f"extra: {sorted(added)} not in the first frame; extra elements "
                             "must be given from the first frame on")
        n = self.n_frames
        for el, ds in self._elements.items():
            arr = arrays[el]
            if arr.shape != ds.shape[1:]:
                raise ValueError(f"state: {el} has shape {arr.shape}, file expects {ds.shape[1:]}")
            ds.resize(n + 1, axis=0)
            ds[n] = arr
        self._key_value.resize(n + 1, axis=0)
        self._key_value[n] = key_data
        import jax

        step = int(jax.device_get(state.step))
        time = float(jax.device_get(state.time))
        self._frame_step.resize(n + 1, axis=0)
        self._frame_time.resize(n + 1, axis=0)
        self._frame_time[n] = time
        self._frame_step[n] = step
        if observables:
            self.append_observables(step, time, observables, flush=False)
        if flush:
            self._f.flush()
        return n

    # -- observables ----------------------------------------------------------------------
    def append_observables(self, step: int, time: float, values: Mapping[str, Any], *,
                           units: Optional[Mapping[str, str]] = None, flush: bool = True) -> None:
        """Append one record of each observable at (step, time)."""
        vals = {k: np.asarray(v)[None] for k, v in values.items()}
        self.append_observable_series(vals, step=[step], time=[time], units=units, flush=flush)

    def append_observable_series(self, values: Mapping[str, Any], *, step=None, time=None,
                                 units: Optional[Mapping[str, str]] = None,
                                 flush: bool = True) -> None:
        """Append T records of each observable: values {name: (T, ...)}, step (T,), time (T,).

        ``step`` / ``time`` default to ``values["step"]`` / ``values["time"]``. Observables
        first written together share one step/time pair (hard links) and must be written
        together afterwards. Units: ``units`` > the writer's ``observable_units`` > none.
        """
        vals = dict(values)
        if step is None:
            if "step" not in vals:
                raise ValueError("observables: give step= or a 'step' series")
            step = vals.pop("step")
        else:
            vals.pop("step", None)
        if time is None:
            if "time" not in vals:
                raise ValueError("observables: give time= or a 'time' series")
            time = vals.pop("time")
        else:
            vals.pop("time", None)
        step = np.atleast_1d(np.asarray(step)).astype(np.int64)
        time = np.atleast_1d(np.asarray(time, dtype=np.float64))
        t = step.shape[0]
        if step.ndim != 1 or time.shape != (t,):
            raise ValueError(f"observables: step {step.shape} and time {time.shape} must be "
                             "equal-length 1-D series")
        arrays = {}
        for name, v in vals.items():
            if not isinstance(name, str) or not name or "/" in name:
                raise ValueError(f"observables: bad name {name!r} (non-empty, no '/')")
            a = np.asarray(v)
            if a.ndim == 0 or a.shape[0] != t:
                raise ValueError(f"observables: {name!r} has shape {a.shape}, expected ({t}, ...)")
            if a.dtype == bool:
                a = a.astype(np.uint8)
            arrays[name] = a
        if not arrays:
            return
        units = dict(units or {})
        # clocks touched by already-known names must be complete in this call
        for cid in {self._obs_clock[n] for n in arrays if n in self._obs}:
            _, _, names = self._clocks[cid]
            missing = names - set(arrays)
            if missing:
                raise ValueError(
                    f"observables: {sorted(missing)} were recorded together with "
                    f"{sorted(names - missing)} and must be given in every call")
        new = [n for n in arrays if n not in self._obs]
        if new:
            og = self._f["observables"]
            cid = len(self._clocks)
            s_ds = t_ds = None
            for name in new:
                a = arrays[name]
                g = og.create_group(name)
                rec = a.shape[1:]
                chunk_rows = max(1, min(1024, (1 << 16) // max(1, int(np.prod(rec)) * a.itemsize)))
                ds = g.create_dataset("value", shape=(0,) + rec, maxshape=(None,) + rec,
                                      dtype=a.dtype, chunks=(chunk_rows,) + rec)
                unit = h5md_unit(units.get(name, self.observable_units.get(name)))
                if unit is not None:
                    ds.attrs["unit"] = _str_attr(unit)
                if s_ds is None:
                    s_ds = g.create_dataset("step", shape=(0,), maxshape=(None,),
                                            dtype=np.int64, chunks=(1024,))
                    t_ds = g.create_dataset("time", shape=(0,), maxshape=(None,),
                                            dtype=np.float64, chunks=(1024,))
                    t_ds.attrs["unit"] = _str_attr("s")
                else:
                    g["step"] = s_ds
                    g["time"] = t_ds
                self._obs[name] = ds
                self._obs_clock[name] = cid
            self._clocks[cid] = (s_ds, t_ds, frozenset(new))
        touched = sorted({self._obs_clock[n] for n in arrays})
        starts = {}
        for cid in touched:
            s_ds, t_ds, names = self._clocks[cid]
            starts[cid] = min([s_ds.shape[0], t_ds.shape[0]]
                              + [self._obs[n].shape[0] for n in names])
        for name, a in arrays.items():
            ds = self._obs[name]
            if a.shape[1:] != ds.shape[1:]:
                raise ValueError(f"observables: {name!r} records have shape {a.shape[1:]}, "
                                 f"the file holds {ds.shape[1:]}")
            n0 = starts[self._obs_clock[name]]
            ds.resize(n0 + t, axis=0)
            ds[n0:] = a.astype(ds.dtype, copy=False)
        for cid in touched:
            s_ds, t_ds, _ = self._clocks[cid]
            n0 = starts[cid]
            t_ds.resize(n0 + t, axis=0)
            t_ds[n0:] = time
            s_ds.resize(n0 + t, axis=0)
            s_ds[n0:] = step
        if flush:
            self._f.flush()

    # -- metadata, truncation, lifetime ---------------------------------------------------
    def set_run_info(self, **info: Any) -> None:
        """Store run metadata as attributes of /parameters/run (stop_reason, wall_time_s, ...).

        Values: str, bool, int, float or 1-D numeric arrays; None deletes the attribute.
        """
        run = self._f["parameters"].require_group("run")
        for k, v in info.items():
            if v is None:
                if k in run.attrs:
                    del run.attrs[k]
            elif isinstance(v, str):
                run.attrs[k] = _str_attr(v)
            else:
                run.attrs[k] = v
        self._f.flush()

    @property
    def run_info(self) -> dict[str, Any]:
        """The attributes of /parameters/run (as written by set_run_info)."""
        run = self._f["parameters"].require_group("run")
        return {k: _decode(v) for k, v in run.attrs.items()}

    def truncate_after_step(self, step: int) -> None:
        """Drop every frame and observable record with step > ``step`` (used by resume)."""
        if self._frame_step is not None:
            steps = self._frame_step[: self.n_frames]
            keep = int(np.searchsorted(steps, step, side="right")) if steps.size else 0
            for ds in list(self._elements.values()) + [self._key_value]:
                ds.resize(keep, axis=0)
            self._frame_step.resize(keep, axis=0)
            self._frame_time.resize(keep, axis=0)
        for cid, (s_ds, t_ds, names) in self._clocks.items():
            n = min([s_ds.shape[0], t_ds.shape[0]] + [self._obs[k].shape[0] for k in names])
            steps = s_ds[:n]
            keep = int(np.searchsorted(steps, step, side="right")) if steps.size else 0
            for k in names:
                self._obs[k].resize(keep, axis=0)
            s_ds.resize(keep, axis=0)
            t_ds.resize(keep, axis=0)
        self._f.flush()

    def flush(self) -> None:
        self._f.flush()

    def close(self) -> None:
        if self._f.id.valid:
            self._f.flush()
            self._f.close()

    def __enter__(self) -> "H5MDWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# =============================================================================================
# Reader
# =============================================================================================

class TimeSeries(NamedTuple):
    """One observable: step (T,), time (T,) s, value (T, ...), unit (SI string or None)."""

    step: np.ndarray
    time: np.ndarray
    value: np.ndarray
    unit: Optional[str]


@dataclass(frozen=True)
class Trajectory:
    """Everything an H5MD file written by :class:`H5MDWriter` holds, as numpy arrays.

    particles: {element: (F, N, ...)} for position, velocity, charge, species, counts,
    temperature, gas_temperature, vib_energy, h, alive (bool); units: {element: unit};
    step (F,), time (F,) s; observables: {name: TimeSeries}; scene_toml: the resolved scene
    text; run_info: /parameters/run attributes.
    """

    path: str
    group: str
    geometry: str
    step: np.ndarray
    time: np.ndarray
    particles: dict[str, np.ndarray]
    units: dict[str, Optional[str]]
    observables: dict[str, TimeSeries]
    scene_toml: str
    species_names: tuple[str, ...]
    charge_numbers: Optional[np.ndarray]
    run_info: dict[str, Any]
    h5md: dict[str, Any]
    keys: Optional[np.ndarray] = None
    key_impl: Optional[str] = None
    box_edges: Optional[np.ndarray] = None
    ids: Optional[np.ndarray] = field(default=None)
    domain: Optional[np.ndarray] = None

    @property
    def n_frames(self) -> int:
        return int(self.step.shape[0])

    @property
    def n_particles(self) -> int:
        return int(self.particles["position"].shape[1])

    def state(self, frame: int = -1) -> State:
        """The State of ``frame`` (negative counts from the end). Needs x64 for float64."""
        import jax.numpy as jnp

        if self.n_frames == 0:
            raise ValueError(f"{self.path}: the file holds no frames")
        if not -self.n_frames <= frame < self.n_frames:
            raise ValueError(f"frame: {frame} out of range for {self.n_frames} frames")
        p = self.particles
        n = self.n_particles

        def get(el, default, dtype=None):
            if el in p:
                return jnp.asarray(p[el][frame])
            return jnp.full((n,), default, dtype=dtype or p["position"].dtype)

        if self.keys is not None:
            key = _key_from_numpy(self.keys[frame], self.key_impl)
        else:
            import jax

            key = jax.random.PRNGKey(0)
        from .state import State

        return State(
            positions=jnp.asarray(p["position"][frame]),
            velocities=jnp.asarray(p["velocity"][frame]) if "velocity" in p
            else jnp.zeros_like(jnp.asarray(p["position"][frame])),
            species=get("species", 0, np.int32),
            counts=get("counts", 1.0),
            temperature=get("temperature", 300.0),
            gas_temperature=get("gas_temperature", 300.0),
            vib_energy=get("vib_energy", 0.0),
            h=get("h", 1.0),
            alive=jnp.asarray(p["alive"][frame]).astype(bool) if "alive" in p
            else jnp.ones((n,), dtype=bool),
            time=jnp.asarray(self.time[frame]),
            step=jnp.asarray(self.step[frame], dtype=jnp.int32),
            key=key,
            lineage=jnp.asarray(p["lineage"][frame], dtype=jnp.int32) if "lineage" in p else None,
        )


def _complete(lengths: Sequence[int]) -> int:
    return int(min(lengths)) if lengths else 0


def read_h5md(path: str | os.PathLike, *, group: Optional[str] = None,
              frames: Optional[slice] = None) -> Trajectory:
    """Read an H5MD file into a :class:`Trajectory` (only complete frames / records).

    ``group``: the particles group (default: the one in /parameters, else the only one).
    ``frames``: a slice of frames to load (default all). Raises ValueError if the file is
    not H5MD or lacks a particles group with a position element.
    """
    p = os.fspath(path)
    try:
        return _read_h5md(p, group=group, frames=frames)
    except (RuntimeError, KeyError) as exc:
        raise ValueError(f"{p}: cannot read ({exc}); if a run is still writing the file, "
                         "try again") from None


def _read_h5md(p: str, *, group: Optional[str], frames: Optional[slice]) -> Trajectory:
    try:
        # no file lock: a run in progress holds the write lock, and reading its flushed
        # frames (summary / plot of a running job) is safe
        f = h5py.File(p, "r", locking=False)
    except OSError as exc:
        raise ValueError(f"{p}: cannot open as HDF5 ({exc})") from None
    with f:
        if "h5md" not in f:
            raise ValueError(f"{p}: not an H5MD file (no /h5md group)")
        h5 = f["h5md"]
        meta = {"version": [int(v) for v in h5.attrs.get("version", [])]}
        for sub in ("author", "creator"):
            if sub in h5:
                meta[sub] = {k: _decode(v) for k, v in h5[sub].attrs.items()}
        par = f["parameters"] if "parameters" in f else None
        if group is None:
            if par is not None and "group" in par.attrs:
                group = _decode(par.attrs["group"])
            elif "particles" in f and len(f["particles"]) == 1:
                group = next(iter(f["particles"]))
            else:
                raise ValueError(f"{p}: give group= (particles groups: "
                                 f"{list(f['particles']) if 'particles' in f else []})")
        if f"particles/{group}/position" not in f:
            raise ValueError(f"{p}: no particles/{group}/position element")
        pg = f[f"particles/{group}"]
        elements = [k for k, v in pg.items() if isinstance(v, h5py.Group) and "value" in v]
        n = _complete([pg["position/step"].shape[0], pg["position/time"].shape[0]]
                      + [pg[e]["value"].shape[0] for e in elements])
        sel = slice(0, n) if frames is None else slice(*frames.indices(n))
        particles: dict[str, np.ndarray] = {}
        units: dict[str, Optional[str]] = {}
        for e in elements:
            arr = pg[e]["value"][sel]
            if e == "alive":
                arr = arr.astype(bool)
            particles[e] = arr
            u = pg[e]["value"].attrs.get("unit")
            units[e] = None if u is None else _decode(u)
        step = pg["position/step"][sel]
        time = pg["position/time"][sel]
        keys = key_impl = None
        if "jaxspark/prng_key/value" in f:
            kv = f["jaxspark/prng_key/value"]
            if kv.shape[0] >= n:
                keys = kv[sel]
                key_impl = _decode(kv.attrs["impl"]) if "impl" in kv.attrs else None
        observables: dict[str, TimeSeries] = {}
        if "observables" in f:
            for name, g in f["observables"].items():
                if not isinstance(g, h5py.Group) or "value" not in g:
                    continue
                m = _complete([g["step"].shape[0], g["time"].shape[0], g["value"].shape[0]])
                u = g["value"].attrs.get("unit")
                observables[name] = TimeSeries(g["step"][:m], g["time"][:m], g["value"][:m],
                                               None if u is None else _decode(u))
        scene = ""
        names: tuple[str, ...] = ()
        charges = None
        run_info: dict[str, Any] = {}
        geometry = None
        if par is not None:
            if "scene_toml" in par:
                scene = _decode(par["scene_toml"][()])
            if "species_names" in par:
                names = tuple(_decode(par["species_names"][()]))
            if "charge_numbers" in par:
                charges = par["charge_numbers"][()]
            if "run" in par:
                run_info = {k: _decode(v) for k, v in par["run"].attrs.items()}
                run_info = {k: (v.tolist() if isinstance(v, np.ndarray) else v)
                            for k, v in run_info.items()}
            geometry = _decode(par.attrs.get("geometry")) if "geometry" in par.attrs else None
        if geometry is None:
            d = particles["position"].shape[-1]
            geometry = {3: "3d", 2: "2d", 1: "1d"}.get(d, "3d")
        edges = pg["box/edges"][()] if "box/edges" in pg else None
        domain = par["domain"][()] if par is not None and "domain" in par else None
        ids = pg["id"][()] if "id" in pg and isinstance(pg["id"], h5py.Dataset) else None
        return Trajectory(path=p, group=group, geometry=geometry, step=step, time=time,
                          particles=particles, units=units, observables=observables,
                          scene_toml=scene, species_names=names, charge_numbers=charges,
                          run_info=run_info, h5md=meta, keys=keys, key_impl=key_impl,
                          box_edges=edges, ids=ids, domain=domain)


def read_state(path: str | os.PathLike, frame: int = -1, *, group: Optional[str] = None) -> State:
    """The State stored as ``frame`` of an H5MD file (bit-identical to what was written)."""
    p = os.fspath(path)
    traj = read_h5md(p, group=group, frames=None)
    return traj.state(frame)


# =============================================================================================
# Checkpoints
# =============================================================================================

class Checkpoint(NamedTuple):
    """state: the State; extra: what the run driver asked to keep (pytree of arrays, rebuilt
    into ``like``'s structure if given, else nested dicts); meta: JSON-able dict."""

    state: State
    extra: Any
    meta: dict[str, Any]


def checkpoint_path(h5md_path: str | os.PathLike) -> str:
    """Where the checkpoint that goes with an H5MD output file lives: ``<out>.ckpt``."""
    return os.fspath(h5md_path) + ".ckpt"


def _write_tree(g: h5py.Group, tree: Any) -> None:
    """Nested mappings of array-likes -> groups/datasets; any other pytree -> flat leaves."""
    import jax

    if isinstance(tree, Mapping):
        g.attrs["kind"] = _str_attr("dict")
        for k, v in tree.items():
            k = str(k)
            if "/" in k or not k:
                raise ValueError(f"extra: bad key {k!r} (non-empty, no '/')")
            if isinstance(v, Mapping):
                _write_tree(g.create_group(k), v)
            elif isinstance(v, str):
                g.attrs[f"str:{k}"] = _str_attr(v)
            elif v is None:
                g.attrs[f"none:{k}"] = np.uint8(1)
            else:
                _write_leaf(g, k, v)
        return
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    g.attrs["kind"] = _str_attr("leaves")
    g.attrs["treedef"] = _str_attr(str(treedef))
    for i, leaf in enumerate(leaves):
        _write_leaf(g, f"leaf_{i:05d}", leaf)


def _write_leaf(g: h5py.Group, name: str, value: Any) -> None:
    import jax

    if hasattr(value, "dtype") and jax.dtypes.issubdtype(value.dtype, jax.dtypes.prng_key):
        data, impl = _key_to_numpy(value)
        ds = g.create_dataset(name, data=data)
        ds.attrs["prng_impl"] = _str_attr(impl)
        return
    arr = np.asarray(jax.device_get(value))
    if arr.dtype.kind not in "biuf" and arr.dtype != bool:
        raise ValueError(f"extra: {name} has unsupported dtype {arr.dtype}")
    g.create_dataset(name, data=arr)


def _read_leaf(ds: h5py.Dataset):
    import jax.numpy as jnp

    data = ds[()]
    if "prng_impl" in ds.attrs:
        return _key_from_numpy(np.asarray(data), _decode(ds.attrs["prng_impl"]))
    return jnp.asarray(data)


def _read_tree(g: h5py.Group, like: Any = None) -> Any:
    import jax

    kind = _decode(g.attrs.get("kind", b"dict"))
    if kind == "leaves":
        names = sorted(k for k in g if k.startswith("leaf_"))
        leaves = [_read_leaf(g[k]) for k in names]
        if like is None:
            return leaves
        treedef = jax.tree_util.tree_structure(like)
        if treedef.num_leaves != len(leaves):
            raise ValueError(f"checkpoint extra: {len(leaves)} leaves stored, the template "
                             f"has {treedef.num_leaves}")
        return jax.tree_util.tree_unflatten(treedef, leaves)
    out: dict[str, Any] = {}
    for k, v in g.items():
        sub_like = like.get(k) if isinstance(like, Mapping) else None
        out[k] = _read_tree(v, sub_like) if isinstance(v, h5py.Group) else _read_leaf(v)
    for k, v in g.attrs.items():
        if k.startswith("str:"):
            out[k[4:]] = _decode(v)
        elif k.startswith("none:"):
            out[k[5:]] = None
    return out


def _fsync_dir(path: str) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def save_checkpoint(path: str | os.PathLike, state: State, extra: Any = None, *,
                    meta: Optional[Mapping[str, Any]] = None) -> str:
    """Write ``state`` (+ ``extra`` pytree, + JSON-able ``meta``) to ``path`` atomically.

    A temporary file in the same directory is written, fsync'ed and renamed over ``path``
    (os.replace), then the directory is fsync'ed: at any instant ``path`` is either the old
    complete checkpoint or the new complete one. float64 arrays round-trip bit-identically.
    """
    import jax

    from ._version import __version__
    from .state import State

    p = os.fspath(path)
    directory = os.path.dirname(os.path.abspath(p))
    fd, tmp = tempfile.mkstemp(prefix=os.path.basename(p) + ".", suffix=".tmp", dir=directory)
    os.close(fd)
    try:
        with h5py.File(tmp, "w") as f:
            f.attrs["format"] = _str_attr("jaxspark-checkpoint")
            f.attrs["format_version"] = np.int32(1)
            f.attrs["jaxspark_version"] = _str_attr(__version__)
            f.attrs["meta"] = _str_attr(json.dumps(dict(meta or {}), sort_keys=True))
            sg = f.create_group("state")
            for name in State._fields:
                if name != "key" and getattr(state, name) is not None:
                    sg.create_dataset(name, data=np.asarray(jax.device_get(getattr(state, name))))
            _write_leaf(sg, "key", state.key)
            if extra is not None:
                _write_tree(f.create_group("extra"), extra)
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, p)
        _fsync_dir(directory)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return p


def load_checkpoint(path: str | os.PathLike, *, like_extra: Any = None) -> Checkpoint:
    """Read a checkpoint written by :func:`save_checkpoint`.

    ``like_extra``: a pytree with the structure of the saved ``extra`` when it was not a
    nested dict (e.g. a NamedTuple carry); its leaves are replaced by the stored ones.
    """
    import jax.numpy as jnp

    from .state import State

    p = os.fspath(path)
    try:
        f = h5py.File(p, "r")
    except OSError as exc:
        raise ValueError(f"{p}: cannot open checkpoint ({exc})") from None
    with f:
        if _decode(f.attrs.get("format", b"")) != "jaxspark-checkpoint":
            raise ValueError(f"{p}: not a jaxspark checkpoint")
        sg = f["state"]
        fields = {}
        for name in State._fields:
            if name == "key":
                fields[name] = _read_leaf(sg["key"])
            elif name == "lineage" and name not in sg:
                fields[name] = None
            else:
                fields[name] = jnp.asarray(sg[name][()])
        state = State(**fields)
        extra = _read_tree(f["extra"], like_extra) if "extra" in f else None
        meta = json.loads(_decode(f.attrs["meta"]))
    return Checkpoint(state=state, extra=extra, meta=meta)


class Resume(NamedTuple):
    """What :func:`resume` hands the run driver: the checkpoint and a writer that appends."""

    checkpoint: Checkpoint
    writer: H5MDWriter
    scene_toml: str


def _check_checkpoint_owner(path: str, ck_path: str, meta: Mapping[str, Any]) -> None:
    """ValueError if the checkpoint's meta names another file: a different run_id, or (files
    without one) a different resolved scene."""
    try:
        with h5py.File(path, "r") as f:
            par = f["parameters"]
            rid = par.attrs.get("run_id")
            rid = None if rid is None else _decode(rid)
            scene = _decode(par["scene_toml"][()]) if "scene_toml" in par else None
    except (OSError, KeyError) as exc:
        raise ValueError(f"{path}: not a readable jaxspark H5MD file ({exc})") from None
    ck_rid, ck_scene = meta.get("run_id"), meta.get("scene_toml")
    if rid is not None and ck_rid is not None:
        if rid != ck_rid:
            raise ValueError(f"{path}: the checkpoint {ck_path!r} belongs to another run "
                             f"(its file was {meta.get('h5md', '?')!r}); not resuming")
    elif scene is not None and ck_scene is not None and scene.strip() != ck_scene.strip():
        raise ValueError(f"{path}: the checkpoint {ck_path!r} was written for another scene "
                         f"(its file was {meta.get('h5md', '?')!r}); not resuming")


def resume(h5md_path: str | os.PathLike, *, like_extra: Any = None) -> Resume:
    """Prepare to continue a run whose output is ``h5md_path``.

    Loads ``checkpoint_path(h5md_path)``, reopens the H5MD file for appending and drops the
    frames and observable records written after the checkpoint's step (they will be written
    again, identically, by the continued run). The caller closes ``writer``.
    """
    p = os.fspath(h5md_path)
    ck_path = checkpoint_path(p)
    if not os.path.exists(ck_path):
        raise ValueError(f"{p}: no checkpoint {ck_path!r} to resume from")
    ck = load_checkpoint(ck_path, like_extra=like_extra)
    _check_checkpoint_owner(p, ck_path, ck.meta)
    try:
        writer = H5MDWriter.reopen(p)
    except OSError as exc:
        raise ValueError(f"{p}: cannot reopen the output file for appending ({exc})") from None
    writer.truncate_after_step(int(ck.state.step))
    scene = ck.meta.get("scene_toml")
    if scene is None:
        with h5py.File(p, "r") as f:
            scene = _decode(f["parameters/scene_toml"][()])
    return Resume(checkpoint=ck, writer=writer, scene_toml=scene)
