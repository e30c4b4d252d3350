"""
ROS adapters of the cameras: Image and CameraInfo messages <-> numpy and CameraModel.

Shared by the simulator (which publishes images and camera_info) and the estimator
(which reads them). Nothing here raises on a bad message: readers get ``None`` and
the reason, to count and warn about.
"""

import struct
from typing import Optional, Tuple

from builtin_interfaces.msg import Time as TimeMsg
import cv2
import numpy as np
from sensor_msgs.msg import CameraInfo, Image

from .camera import CameraModel, check_distortion, check_intrinsics
from .ros_interface import same_serialized, stamp_bytes


def image_msg(img: np.ndarray, stamp: TimeMsg, frame_id: str) -> Image:
    """
    Return a mono8 Image of an (H, W) uint8 array.

    ``data`` is filled from bytes (``tobytes``): assigning the array would walk it
    element by element.
    """
    msg = Image()
    msg.header.stamp = stamp
    msg.header.frame_id = frame_id
    msg.height, msg.width = int(img.shape[0]), int(img.shape[1])
    msg.encoding = 'mono8'
    msg.is_bigendian = 0
    msg.step = int(img.shape[1])
    msg.data = np.ascontiguousarray(img, dtype=np.uint8).tobytes()
    return msg


class ImageEncoder:
    """
    Serialize mono8 Images of one size and frame straight to CDR bytes (Publisher.publish).

    Only the stamp and the pixels change from one frame to the next: the rest of the
    bytes are taken once from rclpy's serialization of a sample, which saves building the
    message and rclpy's conversion of it at every frame. The construction checks a second
    sample against rclpy's bytes (``same_serialized``), and raises RuntimeError where they
    differ.
    """

    def __init__(self, height: int, width: int, frame_id: str) -> None:
        from rclpy.serialization import serialize_message

        self.shape = (int(height), int(width))
        self.frame_id = frame_id
        rng = np.random.default_rng(0)
        sample = rng.integers(0, 256, self.shape, dtype=np.uint8)
        raw = serialize_message(image_msg(sample, TimeMsg(sec=1, nanosec=2), frame_id))
        where = raw.find(sample.tobytes())
        if where < 0:
            raise RuntimeError('ImageEncoder: the pixels are not found in the sample')
        self._head, self._middle = raw[:4], raw[12:where]
        self._tail = raw[where + sample.size:]
        check = rng.integers(0, 256, self.shape, dtype=np.uint8)
        stamp = TimeMsg(sec=1797000000, nanosec=123456789)
        if not same_serialized(self.encode(check, stamp), image_msg(check, stamp, frame_id)):
            raise RuntimeError("ImageEncoder: the bytes differ from rclpy's")

    def encode(self, img: np.ndarray, stamp: TimeMsg) -> bytes:
        """Return the serialized mono8 Image of an (H, W) uint8 array at this stamp."""
        if img.shape != self.shape or img.dtype != np.uint8:
            raise ValueError(f'ImageEncoder: a {self.shape} uint8 image, got {img.shape} '
                             f'{img.dtype}')
        # the array's buffer is joined as it is: one copy of the pixels
        return b''.join((self._head, stamp_bytes(self._head, stamp), self._middle,
                         np.ascontiguousarray(img), self._tail))


def image_to_mono(msg: Image) -> Tuple[Optional[np.ndarray], Optional[str]]:
    """Return (mono8 array, None) or (None, reason) for an Image message."""
    data = msg.data if isinstance(msg.data, (bytes, bytearray)) else bytes(msg.data)
    return _mono(msg.height, msg.width, msg.encoding, msg.step, 0, len(data), data)


def mono_from_raw(raw: bytes) -> Tuple[Optional[np.ndarray], Tuple[int, int], Optional[str]]:
    """
    Return (mono8 array, (sec, nanosec), None) or (None, stamp, reason) of a serialized Image.

    What ``image_to_mono`` does for a message, read straight from the CDR bytes: no
    Image is built and the pixels are not copied (a mono8 image is a read-only view of
    ``raw``). Bytes that do not hold an Image give the reason 'malformed image'. (A new
    MonoDecoder's read: for a stream of one camera's Images, keep one decoder.)
    """
    return MonoDecoder().decode(raw)


class MonoDecoder:
    """
    ``mono_from_raw`` for the Images of one camera: the layout of the last is kept.

    A camera's Images differ from one another in the stamp and the pixels only. Where
    the bytes that ``mono_from_raw`` reads besides those (the encapsulation header,
    frame_id, the size, the encoding, the step and the data's length: not the CDR
    padding between them, which a serializer need not clear) and the length are those
    of the last Image read, the pixels are at the same offset and the header is not
    parsed again; other bytes are parsed in full. Either way the result is what a new
    decoder gives (``mono_from_raw``).
    """

    def __init__(self) -> None:
        self._length = -1
        self._spans: Tuple[Tuple[int, int, bytes], ...] = ()   # (start, end, bytes)
        self._fields: Optional[tuple] = None

    def decode(self, raw: bytes
               ) -> Tuple[Optional[np.ndarray], Tuple[int, int], Optional[str]]:
        """Return what ``mono_from_raw(raw)`` returns."""
        if len(raw) != self._length or any(raw[a:b] != v for a, b, v in self._spans):
            layout = _image_layout(raw)
            if layout is None:
                self._length = -1
                return None, (0, 0), 'malformed image'
            self._fields, spans = layout
            self._spans = tuple((a, b, bytes(raw[a:b])) for a, b in spans)
            self._length = len(raw)
        sec, nanosec = _STAMP[raw[1]].unpack_from(raw, 4)
        img, problem = _mono(*self._fields, raw)
        return img, (sec, nanosec), problem


_STAMP = {0: struct.Struct('>iI'), 1: struct.Struct('<iI')}
"""A serialized message's stamp by its encapsulation's byte order (raw[1]: 1 little)."""


def _image_layout(raw: bytes) -> Optional[tuple]:
    """
    Return the fields of a serialized Image's header and where they lie, or None.

    ``((height, width, encoding, step, offset, size), spans)``: ``offset`` and ``size``
    where the pixel data starts in ``raw`` and its length; ``spans`` the (start, end)
    of the bytes these were read from (the encapsulation header, frame_id, height to
    encoding, step and the data's length). None for bytes that do not hold an Image's
    header and data.
    """
    try:
        if len(raw) < 4 or raw[0] != 0 or raw[1] not in (0, 1):
            raise ValueError('not CDR')
        o = '<' if raw[1] == 1 else '>'
        u32 = struct.Struct(o + 'I')

        def align(at: int) -> int:
            # CDR aligns 4-byte fields on 4 bytes from the start of the payload (byte 4)
            return 4 + ((at - 4 + 3) & ~3)

        def string(at: int) -> Tuple[bytes, int]:
            at = align(at)
            (n,) = u32.unpack_from(raw, at)
            if n < 1 or at + 4 + n > len(raw):
                raise ValueError('string out of the bytes')
            return bytes(raw[at + 4:at + 3 + n]), at + 4 + n

        _, frame_id_end = string(12)
        sizes = align(frame_id_end)
        height, width = struct.unpack_from(o + 'II', raw, sizes)
        encoding, encoding_end = string(sizes + 8)
        at = align(encoding_end + 1)                          # is_bigendian, then step
        (step,) = u32.unpack_from(raw, at)
        (n,) = u32.unpack_from(raw, at + 4)
        if at + 8 + n > len(raw):
            raise ValueError('data out of the bytes')
    except (ValueError, struct.error):
        return None
    spans = ((0, 4), (12, frame_id_end), (sizes, encoding_end), (at, at + 8))
    return (height, width, encoding.decode('ascii', 'replace'), step, at + 8, n), spans


def _mono(height: int, width: int, encoding: str, step: int, offset: int, size: int,
          data) -> Tuple[Optional[np.ndarray], Optional[str]]:
    """Return the mono8 array of these fields, the pixels ``data[offset:offset + size]``."""
    if height == 0 or width == 0 or size == 0:
        return None, 'empty image'
    channels = {'mono8': 1, 'rgb8': 3, 'bgr8': 3}.get(encoding)
    if channels is None:
        return None, f'unsupported encoding {encoding!r}'
    if step < width * channels or size != step * height:
        return None, 'size != step * height'
    buf = np.frombuffer(data, np.uint8, count=size, offset=offset).reshape(height, step)
    img = buf[:, :width * channels].reshape(height, width, channels)
    if channels == 1:
        return np.ascontiguousarray(img[:, :, 0]), None
    code = cv2.COLOR_RGB2GRAY if encoding == 'rgb8' else cv2.COLOR_BGR2GRAY
    return cv2.cvtColor(np.ascontiguousarray(img), code), None


def camera_info_msg(camera: CameraModel, stamp: TimeMsg) -> CameraInfo:
    """Return the CameraInfo of a camera: plumb_bob, K, D, R = I, P = [K | 0]."""
    info = CameraInfo()
    info.header.stamp = stamp
    info.header.frame_id = camera.frame_id
    info.width, info.height = camera.width, camera.height
    info.distortion_model = 'plumb_bob'
    info.d = [float(v) for v in camera.distortion]
    info.k = [float(v) for v in camera.K.ravel()]
    info.r = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
    P = np.zeros((3, 4))
    P[:, :3] = camera.K
    info.p = [float(v) for v in P.ravel()]
    return info


def camera_from_info(msg: CameraInfo, base: CameraModel,
                     image_size: Optional[Tuple[int, int]] = None
                     ) -> Tuple[Optional[CameraModel], Optional[str]]:
    """
    Return the camera a CameraInfo describes, its pose taken from ``base``.

    K, D and the image size come from the message, name and pose ``R0, x0`` from
    ``base``. A message that does not describe a usable camera is refused, never
    raised on: non-finite or absurd K (see ``check_intrinsics``), distortion models
    other than plumb_bob (5 coefficients; an empty d means none) and a
    rational_polynomial (or unnamed) one whose coefficients are all zero, and a size
    other than the images' (``image_size`` (width, height); ``base``'s when None).

    Returns
    -------
    (CameraModel, None) or (None, reason)

    """
    try:
        width, height = int(msg.width), int(msg.height)
        expected = (base.width, base.height) if image_size is None else \
            (int(image_size[0]), int(image_size[1]))
        if (width, height) != expected:
            return None, (f"size {width}x{height} is not the images' "
                          f'{expected[0]}x{expected[1]}')
        K = np.asarray(msg.k, dtype=float)
        if K.size != 9:
            return None, f'k has {K.size} values, not 9'
        K = K.reshape(3, 3)
        reason = check_intrinsics(K, width, height)
        if reason:
            return None, f'K {reason}'
        d = np.asarray(msg.d, dtype=float).reshape(-1)
        model = str(msg.distortion_model)
        if model == 'plumb_bob':
            if d.size == 0:
                d = np.zeros(5)
        elif model in ('rational_polynomial', ''):
            if not np.all(d == 0.0):
                return None, (f'distortion model {model!r} is supported only with all '
                              'coefficients zero')
            d = np.zeros(5)
        else:
            return None, (f'distortion model {model!r} is not supported (plumb_bob, or '
                          'rational_polynomial with zeros)')
        reason = check_distortion(d)
        if reason:
            return None, f'd: {reason}'
        return base.replace(K=K, distortion=d, width=width, height=height), None
    except (TypeError, ValueError, OverflowError) as err:
        return None, f'unusable camera_info: {err}'
