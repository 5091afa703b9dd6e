"""Calibration boards: chessboards and ChArUco boards, their corner detection and printable images.

Board coordinates are metres on the board plane (z = 0), OpenCV's: ``x`` along the board's
rows (to the right in the printed image), ``y`` down the printed image, ``z`` into the board
(away from a viewer in front of it). Detected corners are pixels in OpenCV's convention (pixel
centres at integer coordinates). Every detection names the corners it found by their index into
:attr:`Board.object_points`, so the same physical corner has the same id in every view:

* ChArUco boards are unambiguous (the markers name the corners).
* Chessboards are ordered as OpenCV's ``findChessboardCorners`` orders them, then made
  canonical: mirrored orders (row direction flipped, as if seen from behind) are flipped back,
  and when the square grid is not 180 degrees symmetric (``cols + rows`` odd, e.g. the 9 x 6
  inner-corner board of 10 x 7 squares) the order is reversed when the square colours show the
  board upside down. A symmetric chessboard (:attr:`Board.symmetric`) cannot be told from its
  180 degree rotation: fine for one camera's intrinsics, not for relating cameras.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from functools import cached_property
from typing import ClassVar

import cv2
import numpy as np

from shared.errors import ConfigError

#: ``findChessboardCorners`` flags: OpenCV's defaults plus the quick pre-check (FAST_CHECK only
#: rejects images without a board early; when it passes, detection runs as without it).
CHESSBOARD_FLAGS = (cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
                    | cv2.CALIB_CB_FAST_CHECK)
#: ``cornerSubPix`` termination criteria (OpenCV's calibration test recipe).
SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 30, 0.1)
#: Fewest corners a ChArUco detection must have to be returned.
CHARUCO_MIN_CORNERS = 6
KINDS = ("chessboard", "charuco")


@dataclass(frozen=True)
class Detection:
    """Board corners found in one image.

    ``ids`` (n,) int: indices into :attr:`Board.object_points`, ascending.
    ``corners`` (n, 2) float64: their pixel positions (OpenCV convention).
    """

    ids: np.ndarray
    corners: np.ndarray

    def __post_init__(self) -> None:
        ids = np.asarray(self.ids, dtype=int).ravel()
        corners = np.asarray(self.corners, dtype=np.float64).reshape(-1, 2)
        if len(ids) != len(corners):
            raise ValueError(f"detection: {len(ids)} ids but {len(corners)} corners")
        object.__setattr__(self, "ids", ids)
        object.__setattr__(self, "corners", corners)

    def __len__(self) -> int:
        return len(self.ids)


@dataclass(frozen=True)
class Board:
    """A planar calibration board (use :func:`make_board` or :meth:`from_dict`).

    ``cols, rows``: inner corners for a chessboard, squares for a ChArUco board; ``square`` the
    square side in metres.
    """

    cols: int
    rows: int
    square: float

    kind: ClassVar[str] = ""

    def __post_init__(self) -> None:
        for name in ("cols", "rows"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
                raise ConfigError(f"board: {name} must be an integer, got {value!r}")
        if not np.isfinite(self.square) or self.square <= 0:
            raise ConfigError(f"board: square must be a positive length in metres, "
                              f"got {self.square!r}")

    def __getstate__(self) -> dict:
        # Only the fields: cached OpenCV objects (dictionary, detector) do not pickle.
        return {f.name: getattr(self, f.name) for f in fields(self)}

    def __setstate__(self, state: dict) -> None:
        for name, value in state.items():
            object.__setattr__(self, name, value)

    # -- geometry ---------------------------------------------------------------------------

    @cached_property
    def object_points(self) -> np.ndarray:
        """Corner positions (N, 3) in metres on the board plane (z = 0), indexed by corner id."""
        raise NotImplementedError

    @property
    def n_corners(self) -> int:
        return len(self.object_points)

    @property
    def grid(self) -> tuple[int, int]:
        """(rows, columns) of the corner grid: corner id ``r * columns + c``."""
        raise NotImplementedError

    @property
    def min_corners(self) -> int:
        """The fewest corners a usable detection has."""
        raise NotImplementedError

    @property
    def symmetric(self) -> bool:
        """True when a 180 degree rotated view cannot be told apart (corner ids ambiguous)."""
        return False

    def _squares_extent(self) -> tuple[float, float, float, float]:
        """Board-plane (x0, y0, x1, y1) in metres of the square grid (without margin)."""
        raise NotImplementedError

    def _margin_pixels(self, pixels_per_square: int, margin_squares: float) -> int:
        if isinstance(pixels_per_square, bool) or int(pixels_per_square) != pixels_per_square \
                or pixels_per_square < 8:
            raise ConfigError(f"board image: pixels_per_square must be an integer >= 8, "
                              f"got {pixels_per_square!r}")
        if not np.isfinite(margin_squares) or margin_squares < 0:
            raise ConfigError(f"board image: margin_squares must be >= 0, got {margin_squares!r}")
        return int(np.round(margin_squares * pixels_per_square))

    def image_extent(self, margin_squares: float = 0.5, *,
                     pixels_per_square: int = 100) -> tuple[float, float, float, float]:
        """Board-plane (x0, y0, x1, y1) in metres covered by :meth:`image` with the same
        arguments: (x0, y0) is the outer corner of the image's top-left pixel, (x1, y1) that of
        its bottom-right pixel. The margin is rounded to whole pixels as in :meth:`image`."""
        m = self._margin_pixels(pixels_per_square, margin_squares) / pixels_per_square
        x0, y0, x1, y1 = self._squares_extent()
        s = self.square
        return (x0 - m * s, y0 - m * s, x1 + m * s, y1 + m * s)

    def image(self, pixels_per_square: int = 100, margin_squares: float = 0.5) -> np.ndarray:
        """Printable image (H, W) uint8 of the board with a white margin, ``pixels_per_square``
        pixels per square side; it covers exactly :meth:`image_extent`."""
        raise NotImplementedError

    # -- detection --------------------------------------------------------------------------

    def detect(self, grey: np.ndarray, *, subpix_window: int = 5) -> Detection | None:
        """The board's corners in an image (grey, or colour in OpenCV's BGR order), refined
        with ``cornerSubPix`` over a ``subpix_window`` x ``subpix_window`` window; None when
        the board is not found or fewer than :attr:`min_corners` corners are."""
        raise NotImplementedError

    # -- config -----------------------------------------------------------------------------

    def to_dict(self) -> dict:
        """The board as a TOML table (``[calibration.board]``)."""
        return {"kind": self.kind, "cols": int(self.cols), "rows": int(self.rows),
                "square": float(self.square)}

    @classmethod
    def from_dict(cls, d: dict) -> Board:
        """A board from its TOML table; ConfigError (a ValueError) when it is bad."""
        if not isinstance(d, dict):
            raise ConfigError(f"board: expected a table, got {type(d).__name__}")
        known = {"kind", "cols", "rows", "square", "marker", "dictionary"}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ConfigError(f"board: unknown key(s) {unknown} (known: {sorted(known)})")
        missing = [k for k in ("kind", "cols", "rows", "square") if k not in d]
        if missing:
            raise ConfigError(f"board: missing key(s) {missing}")
        for key in ("cols", "rows"):
            value = d[key]
            if isinstance(value, float) and value.is_integer():
                value = int(value)
            if isinstance(value, bool) or not isinstance(value, int):
                raise ConfigError(f"board: {key} must be an integer, got {value!r}")
        try:
            square = float(d["square"])
            marker = None if d.get("marker") is None else float(d["marker"])
        except (TypeError, ValueError):
            raise ConfigError(f"board: square and marker must be numbers, got "
                              f"{d.get('square')!r}, {d.get('marker')!r}") from None
        kwargs = {}
        if "dictionary" in d:
            kwargs["dictionary"] = d["dictionary"]
        return make_board(d["kind"], int(d["cols"]), int(d["rows"]), square, marker=marker,
                          **kwargs)


@dataclass(frozen=True)
class Chessboard(Board):
    """A chessboard; ``cols`` x ``rows`` INNER corners (OpenCV's patternSize), so
    ``(cols + 1) x (rows + 1)`` squares. Corner id ``r * cols + c`` lies at
    ``(c * square, r * square, 0)``; the outer square diagonal to corner 0 is black."""

    kind: ClassVar[str] = "chessboard"

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.cols < 3 or self.rows < 3:
            raise ConfigError(f"chessboard: needs at least 3 x 3 inner corners, got "
                              f"{self.cols} x {self.rows}")

    @cached_property
    def object_points(self) -> np.ndarray:
        grid = np.indices((self.cols, self.rows)).T.reshape(-1, 2).astype(float)
        return np.hstack([grid * self.square, np.zeros((len(grid), 1))])

    @property
    def min_corners(self) -> int:
        return self.cols * self.rows

    @property
    def grid(self) -> tuple[int, int]:
        return (self.rows, self.cols)

    @property
    def symmetric(self) -> bool:
        return (self.cols + self.rows) % 2 == 0

    def _squares_extent(self) -> tuple[float, float, float, float]:
        s = self.square
        return (-s, -s, self.cols * s, self.rows * s)

    def image(self, pixels_per_square: int = 100, margin_squares: float = 0.5) -> np.ndarray:
        m = self._margin_pixels(pixels_per_square, margin_squares)
        p = int(pixels_per_square)
        i = np.arange(self.cols + 1)
        j = np.arange(self.rows + 1)
        black = (i[None, :] + j[:, None]) % 2 == 0  # square (i, j) = column i, row j
        squares = np.where(black, 0, 255).astype(np.uint8)
        squares = np.repeat(np.repeat(squares, p, axis=0), p, axis=1)
        return cv2.copyMakeBorder(squares, m, m, m, m, cv2.BORDER_CONSTANT, value=255)

    def detect(self, grey: np.ndarray, *, subpix_window: int = 5) -> Detection | None:
        grey = to_grey(grey)
        win = _window(subpix_window)
        found, corners = cv2.findChessboardCorners(grey, (self.cols, self.rows),
                                                   flags=CHESSBOARD_FLAGS)
        if not found or corners is None or len(corners) != self.cols * self.rows:
            return None
        corners = cv2.cornerSubPix(grey, corners, (win, win), (-1, -1), SUBPIX_CRITERIA)
        grid = self._canonical(grey, corners.reshape(self.rows, self.cols, 2).astype(np.float64))
        return Detection(np.arange(self.cols * self.rows), grid.reshape(-1, 2))

    def _canonical(self, grey: np.ndarray, grid: np.ndarray) -> np.ndarray:
        """The (rows, cols, 2) corner grid in canonical order (see the module docstring)."""
        # Seen from the front, the outer corners 0 -> cols-1 -> last -> (rows-1)*cols turn
        # clockwise on screen (positive shoelace area with y down); a mirrored order does not.
        quad = np.array([grid[0, 0], grid[0, -1], grid[-1, -1], grid[-1, 0]])
        area = np.sum(quad[:, 0] * np.roll(quad[:, 1], -1) - np.roll(quad[:, 0], -1) * quad[:, 1])
        if area < 0:
            grid = grid[:, ::-1]
        if self.symmetric:
            return grid
        # Inner square with top-left corner (c, r) is black when c + r is even; compare the
        # image at the square centres (through the grid's homography) with that pattern.
        c, r = np.meshgrid(np.arange(self.cols - 1) + 0.5, np.arange(self.rows - 1) + 0.5)
        src = np.indices((self.cols, self.rows)).T.reshape(-1, 2).astype(np.float32)
        H, _ = cv2.findHomography(src, grid.reshape(-1, 2).astype(np.float32), 0)
        if H is None:
            return grid
        centres = cv2.perspectiveTransform(
            np.stack([c.ravel(), r.ravel()], axis=-1)[:, None].astype(np.float64), H)
        centres = centres.reshape(-1, 2).astype(np.float32)
        values = cv2.remap(grey, centres[:, None, 0].copy(), centres[:, None, 1].copy(),
                           cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).ravel()
        black = ((np.floor(c) + np.floor(r)).ravel() % 2) == 0
        if values[black].mean() > values[~black].mean():
            grid = grid[::-1, ::-1]
        return grid


@dataclass(frozen=True)
class CharucoBoard(Board):
    """A ChArUco board of ``cols`` x ``rows`` SQUARES (``(cols-1) x (rows-1)`` inner corners),
    ArUco markers of side ``marker`` metres from the OpenCV dictionary ``dictionary``, in
    OpenCV's (>= 4.6) layout. Corner positions are OpenCV's ``getChessboardCorners()``."""

    marker: float
    dictionary: str

    kind: ClassVar[str] = "charuco"

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.cols < 3 or self.rows < 3:
            raise ConfigError(f"charuco board: needs at least 3 x 3 squares, got "
                              f"{self.cols} x {self.rows}")
        if not np.isfinite(self.marker) or not 0 < self.marker < self.square:
            raise ConfigError(f"charuco board: marker must be positive and smaller than the "
                              f"square ({self.square}), got {self.marker!r}")
        n_markers = (self.cols * self.rows) // 2
        size = self._dictionary.bytesList.shape[0]
        if n_markers > size:
            raise ConfigError(f"charuco board: {self.cols} x {self.rows} squares need "
                              f"{n_markers} markers, dictionary {self.dictionary} has {size}")

    @cached_property
    def _dictionary(self):
        name = self.dictionary
        code = getattr(cv2.aruco, name, None) if isinstance(name, str) \
            and name.startswith("DICT_") else None
        if not isinstance(code, int):
            known = sorted(n for n in dir(cv2.aruco) if n.startswith("DICT_"))
            raise ConfigError(f"charuco board: unknown dictionary {name!r} (known: "
                              f"{', '.join(known)})")
        return cv2.aruco.getPredefinedDictionary(code)

    @cached_property
    def cv_board(self):
        """The ``cv2.aruco.CharucoBoard``."""
        return cv2.aruco.CharucoBoard((self.cols, self.rows), float(self.square),
                                      float(self.marker), self._dictionary)

    @cached_property
    def _detector(self):
        # Recover missed markers from the board layout, and decode small or oblique markers
        # more reliably (finer cell sampling, smaller markers allowed): on the board studio's
        # far, tilted views this finds every corner in 97% of the views instead of 82%.
        charuco = cv2.aruco.CharucoParameters()
        charuco.tryRefineMarkers = True
        markers = cv2.aruco.DetectorParameters()
        markers.perspectiveRemovePixelPerCell = 8
        markers.perspectiveRemoveIgnoredMarginPerCell = 0.2
        markers.minMarkerPerimeterRate = 0.01
        return cv2.aruco.CharucoDetector(self.cv_board, charuco, markers)

    @cached_property
    def object_points(self) -> np.ndarray:
        pts = np.asarray(self.cv_board.getChessboardCorners(), dtype=np.float64).reshape(-1, 3)
        # float32 in OpenCV; snap to the exact grid so the metres are exact.
        return np.round(pts / self.square) * self.square

    @property
    def min_corners(self) -> int:
        return min(CHARUCO_MIN_CORNERS, (self.cols - 1) * (self.rows - 1))

    @property
    def grid(self) -> tuple[int, int]:
        return (self.rows - 1, self.cols - 1)

    def _squares_extent(self) -> tuple[float, float, float, float]:
        return (0.0, 0.0, self.cols * self.square, self.rows * self.square)

    def image(self, pixels_per_square: int = 100, margin_squares: float = 0.5) -> np.ndarray:
        m = self._margin_pixels(pixels_per_square, margin_squares)
        p = int(pixels_per_square)
        size = (self.cols * p + 2 * m, self.rows * p + 2 * m)
        return self.cv_board.generateImage(size, marginSize=m, borderBits=1)

    def to_dict(self) -> dict:
        return {**super().to_dict(), "marker": float(self.marker),
                "dictionary": self.dictionary}

    def detect(self, grey: np.ndarray, *, subpix_window: int = 5) -> Detection | None:
        """The board's corners (see :meth:`Board.detect`): OpenCV's ChArUco detection, then
        ``cornerSubPix`` on a copy of the image with the detected markers painted white.

        The markers' edges lie only ``(square - marker) / 2`` from the corners; inside the
        subpixel window they pull ``cornerSubPix`` off the corner (0.1-0.7 px on small or
        oblique boards). Painting them out gives the accuracy of a plain chessboard.
        """
        grey = to_grey(grey)
        win = _window(subpix_window)
        corners, ids, marker_corners, _ = self._detector.detectBoard(grey)
        if ids is None or corners is None or len(ids) < self.min_corners:
            return None
        ids = ids.reshape(-1, 1).astype(np.int32)
        if self.cv_board.checkCharucoCornersCollinear(ids):
            return None
        start = corners.reshape(-1, 1, 2).astype(np.float32)
        clean = self._paint_markers(grey, marker_corners)
        refined = cv2.cornerSubPix(clean, start.copy(), (win, win), (-1, -1), SUBPIX_CRITERIA)
        moved = np.linalg.norm((refined - start).reshape(-1, 2), axis=1) > max(2.0, 0.5 * win)
        refined[moved] = start[moved]  # a refinement that ran off: keep OpenCV's corner
        order = np.argsort(ids.ravel(), kind="stable")
        return Detection(ids.ravel()[order], refined.reshape(-1, 2)[order])

    def _paint_markers(self, grey: np.ndarray, marker_corners) -> np.ndarray:
        """A copy of ``grey`` with every detected marker (grown by up to 1 px, at most half
        the white gap around it) filled with its own white level (95th percentile)."""
        out = grey.copy()
        h, w = grey.shape
        gap = (self.square - self.marker) / (2 * self.marker)  # white gap / marker side
        for quad in marker_corners or ():
            q = np.asarray(quad, dtype=np.float64).reshape(4, 2)
            side = np.mean(np.linalg.norm(q - np.roll(q, 1, axis=0), axis=1))
            if not np.isfinite(side) or side < 2:
                continue
            grow = min(1.0, 0.5 * gap * side)
            centre = q.mean(axis=0)
            # Grow outwards by ``grow`` px along the diagonals' directions (to first order).
            r = np.linalg.norm(q - centre, axis=1, keepdims=True)
            q_big = centre + (q - centre) * (1 + grow * np.sqrt(2) / np.maximum(r, 1e-9))
            x0, y0 = np.maximum(np.floor(q_big.min(axis=0)).astype(int) - 1, 0)
            x1, y1 = np.minimum(np.ceil(q_big.max(axis=0)).astype(int) + 2, (w, h))
            if x1 <= x0 or y1 <= y0:
                continue
            crop = out[y0:y1, x0:x1]
            inner = np.zeros(crop.shape, np.uint8)
            cv2.fillConvexPoly(inner, np.round((q - (x0, y0)) * 16).astype(np.int32), 1,
                               cv2.LINE_8, 4)
            values = grey[y0:y1, x0:x1][inner > 0]
            if len(values) == 0:
                continue
            mask = np.zeros(crop.shape, np.uint8)
            cv2.fillConvexPoly(mask, np.round((q_big - (x0, y0)) * 16).astype(np.int32), 1,
                               cv2.LINE_8, 4)
            crop[mask > 0] = np.uint8(np.percentile(values, 95))
        return out


def make_board(kind: str, cols: int, rows: int, square: float, *, marker: float | None = None,
               dictionary: str = "DICT_4X4_50") -> Board:
    """A calibration board.

    Parameters
    ----------
    kind : "chessboard" or "charuco"
    cols, rows : int
        Chessboard: inner corners (OpenCV's patternSize, e.g. 9, 6). ChArUco: squares (e.g.
        7, 5 for 6 x 4 inner corners).
    square : float
        Square side in metres.
    marker : float, optional
        ChArUco marker side in metres (default 0.75 * square); not for chessboards.
    dictionary : str
        ChArUco marker dictionary, a ``cv2.aruco`` name such as ``"DICT_4X4_50"``.

    Raises ConfigError (a ValueError) naming the bad argument.
    """
    if kind not in KINDS:
        raise ConfigError(f"board: unknown kind {kind!r} (known: {', '.join(KINDS)})")
    try:
        square = float(square)
        marker = None if marker is None else float(marker)
    except (TypeError, ValueError):
        raise ConfigError(f"board: square and marker must be lengths in metres, got "
                          f"{square!r}, {marker!r}") from None
    if kind == "chessboard":
        if marker is not None:
            raise ConfigError("chessboard: marker applies to charuco boards only")
        return Chessboard(cols, rows, square)
    return CharucoBoard(cols, rows, square, 0.75 * square if marker is None else marker,
                        dictionary)


def to_grey(image: np.ndarray) -> np.ndarray:
    """A uint8 grey image (H, W) of a grey, BGR or BGRA image (any numeric dtype: rescaled)."""
    image = np.asarray(image)
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[..., 0]
    if image.ndim == 3 and image.shape[2] in (3, 4):
        if image.dtype != np.uint8:
            image = _to_uint8(image)
        code = cv2.COLOR_BGR2GRAY if image.shape[2] == 3 else cv2.COLOR_BGRA2GRAY
        image = cv2.cvtColor(image, code)
    if image.ndim != 2:
        raise ValueError(f"image must be grey (H, W) or colour (H, W, 3|4), got shape "
                         f"{image.shape}")
    if image.dtype != np.uint8:
        image = _to_uint8(image)
    return np.ascontiguousarray(image)


def _to_uint8(image: np.ndarray) -> np.ndarray:
    if image.dtype == bool:
        return image.astype(np.uint8) * 255
    if np.issubdtype(image.dtype, np.integer) and image.min() >= 0 and image.max() <= 255:
        return image.astype(np.uint8)
    image = image.astype(np.float64)
    if np.issubdtype(image.dtype, np.floating) and image.min() >= 0 and image.max() <= 1.0:
        return np.round(image * 255).astype(np.uint8)
    return cv2.normalize(image, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)


def _window(subpix_window: int) -> int:
    if isinstance(subpix_window, bool) or int(subpix_window) != subpix_window \
            or subpix_window < 1:
        raise ValueError(f"subpix_window must be a positive integer, got {subpix_window!r}")
    return int(subpix_window)
