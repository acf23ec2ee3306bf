"""The restricted unpickler of lsw checkpoints (lsw.slam.checkpoint): a checkpoint is data, not code.

``StateUnpickler`` resolves only the (module, name) pairs of ``ALLOWED_GLOBALS`` — the lsw state classes,
the checkpoint's array / device rebuilders, the two default loop-closure functions, NumPy's array, dtype and
random-generator reconstructors, a few inert builtins (set, frozenset, complex, slice, range,
OrderedDict, deque) — plus the config dataclasses of ``lsw.config`` and Warp's scalar / vector / matrix
types. Anything else (``builtins.eval`` / ``exec`` / ``getattr`` / ``__import__``, ``os.system``,
``subprocess``, dotted names such as ``SLAM.__init__.__globals__``, any other module) is a one-line
ValueError raised before the module is even imported, so no ``__reduce__`` of a crafted file runs.
A class that moves or a new state class must be added here (``tests/test_checkpoint_safety.py`` saves and
loads the state of both trackers).
"""
from __future__ import annotations

import dataclasses
import pickle
import re

_LSW_STATE = {
    "lsw.slam.system": ("SLAM", "FrameResult"),
    "lsw.slam.submap": ("Submap",),
    "lsw.slam.frontend.tracking": ("Tracker", "TrackResult"),
    "lsw.slam.frontend.tracking_gn": ("GaussNewtonTracker", "GNResult"),
    "lsw.slam.frontend.tracking_step": ("TrackingStep", "FinalEvaluation"),
    "lsw.slam.frontend.mapping": ("Mapper",),
    "lsw.slam.frontend.mapping_step": ("MappingStep",),
    "lsw.slam.harness": ("StepHarness", "HarnessStatus"),
    "lsw.slam.align": ("AlignWeights", "AlignStep", "LevenbergMarquardt"),
    "lsw.slam.loop.closer": ("LoopCloser", "LoopCandidate", "LoopEdgeRecord", "LoopClosureReport"),
    "lsw.slam.loop.detection": ("PlaceRecognizer",),
    "lsw.slam.loop.registration.register": ("RegistrationResult", "register_submaps"),
    "lsw.slam.pgo.graph": ("Edge", "PoseGraph"),
    "lsw.slam.pgo.solver": ("PGOResult", "optimize_pose_graph"),
    "lsw.kernels.types": ("Gaussians", "Camera"),
    "lsw.io.types": ("Intrinsics", "Frame"),
    "lsw.slam.checkpoint": ("_rebuild_array", "_rebuild_device", "_dropped_cache"),
}
_NUMPY = {
    # arrays only through _frombuffer (protocol 5: the array's bytes are in the file), never ndarray(shape) /
    # _reconstruct, which would allocate whatever shape a file declares
    "numpy": ("dtype",),
    "numpy._core.numeric": ("_frombuffer",), "numpy.core.numeric": ("_frombuffer",),
    "numpy._core.multiarray": ("scalar",), "numpy.core.multiarray": ("scalar",),
    "numpy.random._pickle": ("__bit_generator_ctor", "__generator_ctor", "__randomstate_ctor"),
    "numpy.random.bit_generator": ("SeedSequence", "__pyx_unpickle_SeedSequence"),
    "numpy.random._pcg64": ("PCG64", "PCG64DXSM"), "numpy.random._mt19937": ("MT19937",),
    "numpy.random._philox": ("Philox",), "numpy.random._sfc64": ("SFC64",),
    "numpy.random._generator": ("Generator",), "numpy.random.mtrand": ("RandomState",),
}
_BUILTINS = {"builtins": ("set", "frozenset", "complex", "slice", "range"),
             "collections": ("OrderedDict", "deque")}
ALLOWED_GLOBALS = frozenset((m, n) for table in (_LSW_STATE, _NUMPY, _BUILTINS) for m, ns in table.items()
                            for n in ns)
_WARP_TYPES = ("warp.types", "warp._src.types")
_WARP_DTYPE = re.compile(r"(?:u?int(?:8|16|32|64)|float(?:16|32|64)|bool|"
                         r"(?:vec|mat|quat|transform|spatial_vector|spatial_matrix)\w*)")


def _allowed(module: str, name: str) -> bool:
    """Whether the restricted unpickler may resolve ``module.name`` (see the module doc)."""
    if (module, name) in ALLOWED_GLOBALS:
        return True
    if module == "lsw.config":        # the config dataclasses (plain fields, checked on use)
        return name.endswith("Config") and name.isidentifier()
    return module in _WARP_TYPES and _WARP_DTYPE.fullmatch(name) is not None


class StateUnpickler(pickle.Unpickler):
    """Unpickler that resolves only allow-listed globals; anything else is a ValueError (never imported)."""

    def __init__(self, file, path):
        super().__init__(file)
        self._path = path

    def find_class(self, module, name):
        if not _allowed(module, name):
            raise ValueError(f"checkpoint {self._path}: refused to load {module}.{name} (not lsw state: a "
                             f"checkpoint can only hold data, this file would run code)")
        obj = super().find_class(module, name)
        if module == "lsw.config" and not (isinstance(obj, type) and dataclasses.is_dataclass(obj)):
            raise ValueError(f"checkpoint {self._path}: refused to load {module}.{name} (not a config class)")
        if module in _WARP_TYPES and not isinstance(obj, type):
            raise ValueError(f"checkpoint {self._path}: refused to load {module}.{name} (not a Warp type)")
        return obj


def check_stream(payload: bytes, path) -> None:
    """Walk the pickle opcodes of ``payload`` (``pickletools.genops``: it reads every counted argument from
    the bytes actually there) before the C unpickler sees them: CPython's unpickler allocates a
    BINBYTES8 / BYTEARRAY8 / BINUNICODE8 argument of the declared length before reading it, so one flipped
    bit in a length would allocate gigabytes. A declared length past the end, a frame larger than the
    rest or an unknown opcode is a one-line ValueError naming ``path``."""
    import pickletools

    try:
        for op, arg, pos in pickletools.genops(payload):
            if op.name == "FRAME" and arg > len(payload) - pos:
                raise ValueError(f"frame of {arg} bytes at byte {pos}, only {len(payload) - pos} remain")
    except Exception as exc:  # ValueError from genops (short data, unknown opcode), struct errors
        first = (str(exc).splitlines() or [type(exc).__name__])[0][:200]
        raise ValueError(f"checkpoint {path}: corrupt pickle stream ({first})") from None
