"""Every error tactedge raises, under one base class.

Errors from third-party libraries (hidapi, pyusb, onnxruntime, h5py) are
translated at the boundary into these classes, with the original kept as
``__cause__``. The tree::

    TactedgeError
    ├── ConfigError (ValueError)           nonsense arguments, bad geometry or window spec
    ├── MissingDependencyError (ImportError)  an optional extra is not installed; names it
    ├── PreprocessError                    the C core refused its input
    ├── ProtocolError                      bytes that cannot be a valid report (strict decode only)
    ├── SourceError                        a frame source failed
    │   ├── DeviceNotFoundError            no skin matches the URL
    │   ├── DevicePermissionError          the OS refused access (udev rule hint)
    │   ├── DeviceBusyError                another process holds the device
    │   ├── DeviceDisconnectedError        the skin went away mid-stream
    │   └── SourceTimeoutError (TimeoutError)  no data within the timeout
    ├── DatasetError                       a dataset file is unreadable or inconsistent
    │   └── GeometryMismatchError          dataset geometry disagrees with the model
    ├── BundleError                        a model bundle cannot be honoured
    │   ├── BundleCorruptError             not a readable ONNX file / metadata broken
    │   ├── BundleVersionError             unknown bundle format version
    │   └── BundleGeometryError            the source cannot supply the bundle's geometry
    ├── ExportError                        a run cannot be exported to a bundle
    │   └── VerificationError              the exported graph failed a check; nothing written
    ├── RecalibrationError                 a new head cannot be fitted or written; nothing written
    │   └── ShotError                      a recorded sample is unusable (names the sample)
    ├── DaemonError                        the daemon cannot serve (socket in use) or a client
    │                                      cannot reach it or was refused
    └── BenchmarkError                     a measurement cannot be taken (its C module is
                                           not built, or stale)
"""

from __future__ import annotations

__all__ = [
    "BenchmarkError",
    "BundleCorruptError",
    "BundleError",
    "BundleGeometryError",
    "BundleVersionError",
    "ConfigError",
    "DaemonError",
    "DatasetError",
    "DeviceBusyError",
    "DeviceDisconnectedError",
    "DeviceNotFoundError",
    "DevicePermissionError",
    "ExportError",
    "GeometryMismatchError",
    "MissingDependencyError",
    "PreprocessError",
    "ProtocolError",
    "RecalibrationError",
    "ShotError",
    "SourceError",
    "SourceTimeoutError",
    "TactedgeError",
    "VerificationError",
    "missing_extra",
    "require",
]


class TactedgeError(Exception):
    """Base class of every error raised by tactedge."""


class ConfigError(TactedgeError, ValueError):
    """An argument, geometry or window specification makes no sense."""


class MissingDependencyError(TactedgeError, ImportError):
    """An optional dependency is missing; the message names the extra to install."""

    def __init__(self, module: str, extra: str, purpose: str = "") -> None:
        self.module = module
        self.extra = extra
        what = f" for {purpose}" if purpose else ""
        super().__init__(
            f"the optional module {module!r} is needed{what}; "
            f"install it with: pip install 'tactedge[{extra}]'"
        )


class BenchmarkError(TactedgeError):
    """A measurement cannot be taken: its C module is not built, or is stale."""


class PreprocessError(TactedgeError):
    """The preprocessing core refused its input (wrong shape, dtype, size)."""


class ProtocolError(TactedgeError):
    """Bytes that cannot be decoded as a valid report (raised only by strict APIs)."""


class SourceError(TactedgeError):
    """A frame source failed."""


class DeviceNotFoundError(SourceError):
    """No skin matches the requested URL."""


class DevicePermissionError(SourceError, PermissionError):
    """The operating system refused access to the device."""


class DeviceBusyError(SourceError):
    """Another process holds the device."""


class DeviceDisconnectedError(SourceError):
    """The skin disappeared while streaming."""


class SourceTimeoutError(SourceError, TimeoutError):
    """No data arrived within the timeout."""


class DatasetError(TactedgeError):
    """A dataset is unreadable, inconsistent or refused."""


class GeometryMismatchError(DatasetError):
    """A dataset's geometry disagrees with the model's."""


class BundleError(TactedgeError):
    """A model bundle cannot be honoured."""


class BundleCorruptError(BundleError):
    """The bundle is not a readable ONNX file, or its metadata is broken."""


class BundleVersionError(BundleError):
    """The bundle declares a format version this runtime does not know."""


class BundleGeometryError(BundleError):
    """The bundle needs a geometry the source cannot supply."""


class ExportError(TactedgeError):
    """A training run cannot be exported to a model bundle."""


class VerificationError(ExportError):
    """The exported graph failed a verification check; no bundle was written."""


# The optional modules of pyproject.toml's extras, by top-level import name.
EXTRAS: dict[str, str] = {
    "torch": "train", "onnx": "train", "onnxscript": "train",
    "hid": "hid", "usb": "usb", "libusb_package": "usb",
    "h5py": "tactmat", "matplotlib": "plot",
    "rclpy": "ros", "std_msgs": "ros", "std_srvs": "ros", "diagnostic_msgs": "ros",
    "builtin_interfaces": "ros", "sensor_msgs": "ros",
}


def missing_extra(exc: ImportError, purpose: str = "") -> MissingDependencyError | None:
    """The error naming the extra to install, when ``exc`` is a missing optional module.

    The CLI turns any such ``ModuleNotFoundError`` (``import torch`` on the robot-side
    install, which has no ``train`` extra) into one line; None for any other import error.
    """
    if isinstance(exc, MissingDependencyError):
        return exc
    name = (exc.name or "").partition(".")[0] if isinstance(exc, ModuleNotFoundError) else ""
    extra = EXTRAS.get(name)
    return None if extra is None else MissingDependencyError(name, extra, purpose)


def require(module: str, extra: str, purpose: str = "") -> object:
    """Import an optional module or raise :class:`MissingDependencyError` naming the extra."""
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise MissingDependencyError(module, extra, purpose) from exc


class RecalibrationError(TactedgeError):
    """A recalibration cannot fit or write a head; the parent bundle is untouched."""


class ShotError(RecalibrationError):
    """A recorded sample (a shot) is unusable: NaN, saturated, not in contact, a duplicate."""


class DaemonError(TactedgeError):
    """The daemon cannot serve (its socket is in use), or a client cannot reach it."""
