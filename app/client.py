"""Typed synchronous client of the lidar-reloc REST service (httpx); a non-2xx answer raises ServiceError."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any, Self

import httpx
import numpy as np

from app.api.models import (
    AdaptationCreated,
    AdaptationParamsIn,
    CameraIn,
    JobInfo,
    MapCreated,
    MapInfo,
    MapList,
    PriorIn,
    Readiness,
    RelocalizeOptions,
    RelocalizeResponse,
    StreamIn,
)
from app.geometry import invert_pose
from app.io.types import PinholeCamera
from app.types import PosePrior


class ServiceError(Exception):
    """A non-2xx answer: HTTP status, machine-readable code, message, Retry-After (s) when given."""

    def __init__(self, status: int, code: str, message: str, retry_after_s: float | None = None) -> None:
        super().__init__(f"{status} {code}: {message}")
        self.status, self.code, self.message, self.retry_after_s = status, code, message, retry_after_s


class JobFailed(ServiceError):
    """wait_for_job: the job ended in state failed."""


def _raise_for(response: httpx.Response) -> None:
    if response.is_success:
        return
    try:
        body = response.json()
        code, message = str(body.get("code", "error")), str(body.get("message", response.text))
    except (ValueError, AttributeError):
        code, message = "error", response.text[:500]
    retry = response.headers.get("retry-after")
    raise ServiceError(
        response.status_code, code, message, float(retry) if retry and retry.isdigit() else None
    )


def _file_part(source: str | Path | bytes, default_name: str) -> tuple[str, bytes]:
    if isinstance(source, bytes):
        return default_name, source
    path = Path(source)
    return path.name, path.read_bytes()


def _rows_text(rows: np.ndarray) -> bytes:
    """A (N, M) array as N whitespace-separated text lines (9 significant digits), as files upload it."""
    return "".join(" ".join(f"{v:.9g}" for v in row) + "\n" for row in rows).encode()


def encode_png(image: np.ndarray) -> bytes:
    import cv2

    ok, encoded = cv2.imencode(".png", image)
    if not ok:
        raise ValueError("PNG encoding failed")
    return encoded.tobytes()


class LidarRelocClient:
    """Sync client; use as a context manager or call close()."""

    def __init__(
        self,
        base_url: str,
        api_key: str | None = None,
        timeout_s: float = 60.0,
        transport: httpx.BaseTransport | None = None,
    ) -> None:
        headers = {"Authorization": f"Bearer {api_key}"} if api_key else {}
        self._http = httpx.Client(base_url=base_url, headers=headers, timeout=timeout_s, transport=transport)

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._http.close()

    def _request(self, method: str, url: str, **kwargs: Any) -> httpx.Response:
        response = self._http.request(method, url, **kwargs)
        _raise_for(response)
        return response

    def healthy(self) -> bool:
        return self._http.get("/healthz").status_code == 200

    def readiness(self) -> Readiness:
        response = self._http.get("/readyz")
        if response.status_code not in (200, 503):
            _raise_for(response)
        return Readiness.model_validate(response.json())

    def metrics(self) -> str:
        return self._request("GET", "/metrics").text

    def create_map(
        self, cloud: str | Path | bytes, trajectory: str | Path | bytes, name: str, params: dict | None = None
    ) -> MapCreated:
        """Upload a map (operator key). bytes sources are sent as cloud.pcd / trajectory.tum."""
        files = {
            "cloud": _file_part(cloud, "cloud.pcd"),
            "trajectory": _file_part(trajectory, "trajectory.tum"),
        }
        data = {"name": name, **({"params": json.dumps(params)} if params else {})}
        return MapCreated.model_validate(self._request("POST", "/v1/maps", files=files, data=data).json())

    def adapt_map(
        self,
        map_id: str,
        images: list[str | Path | bytes | np.ndarray],
        poses: str | Path | bytes | np.ndarray,
        camera: PinholeCamera | CameraIn | dict,
        params: AdaptationParamsIn | dict | None = None,
        priors: str | Path | bytes | np.ndarray | None = None,
    ) -> AdaptationCreated:
        """Start adapting a ready map to camera images (paths, PNG/JPEG bytes or 8-bit arrays) with their
        poses: a TUM/KITTI file (path or bytes) or (N, 4, 4) T_map_camera, one per image (operator key).

        With params ``{"poses": "odometry"}`` the poses are a drive's odometry and the service labels the
        images itself; ``priors``: then (N, 3) prior positions in the map frame, or a file of "x y z" rows."""
        parts = []
        for k, image in enumerate(images):
            if isinstance(image, np.ndarray):
                parts.append(("images", (f"{k:05d}.png", encode_png(image))))
            else:
                parts.append(("images", _file_part(image, f"{k:05d}.png")))
        if isinstance(poses, np.ndarray):
            poses = _rows_text(np.asarray(poses, np.float64).reshape(-1, 4, 4)[:, :3, :].reshape(-1, 12))
        parts.append(("poses", _file_part(poses, "poses.txt")))
        if isinstance(priors, np.ndarray):
            priors = _rows_text(np.asarray(priors, np.float64).reshape(-1, 3))
        if priors is not None:
            parts.append(("priors", _file_part(priors, "priors.txt")))
        data = {"camera": _camera_json(camera)}
        if isinstance(params, AdaptationParamsIn):
            data["params"] = params.model_dump_json(exclude_none=True)
        elif params:
            data["params"] = json.dumps(params)  # checked by the service (422 naming the field)
        response = self._request("POST", f"/v1/maps/{map_id}/adaptation", files=parts, data=data)
        return AdaptationCreated.model_validate(response.json())

    def get_job(self, job_id: str) -> JobInfo:
        return JobInfo.model_validate(self._request("GET", f"/v1/jobs/{job_id}").json())

    def wait_for_job(self, job_id: str, timeout_s: float = 600.0, poll_s: float = 0.2) -> JobInfo:
        """Poll until the job succeeded (returned) or failed (JobFailed); TimeoutError after timeout_s."""
        deadline = time.monotonic() + timeout_s
        while True:
            job = self.get_job(job_id)
            if job.state == "succeeded":
                return job
            if job.state == "failed":
                raise JobFailed(200, "job_failed", job.message or "the job failed")
            if time.monotonic() > deadline:
                raise TimeoutError(
                    f"job {job_id} still {job.state} ({job.stage}, {job.progress:.0%}) after {timeout_s} s"
                )
            time.sleep(poll_s)

    def list_maps(self) -> list[MapInfo]:
        return MapList.model_validate(self._request("GET", "/v1/maps").json()).maps

    def get_map(self, map_id: str) -> MapInfo:
        return MapInfo.model_validate(self._request("GET", f"/v1/maps/{map_id}").json())

    def update_map(self, map_id: str, localization: dict) -> MapInfo:
        """Replace a map's fine-stage settings (operator key); {} restores the defaults."""
        response = self._request("PATCH", f"/v1/maps/{map_id}", json={"localization": localization})
        return MapInfo.model_validate(response.json())

    def delete_map(self, map_id: str) -> None:
        self._request("DELETE", f"/v1/maps/{map_id}")

    def panorama_png(self, map_id: str, index: int) -> bytes:
        return self._request("GET", f"/v1/maps/{map_id}/panoramas/{index}.png").content

    def relocalize(
        self,
        map_id: str,
        image: str | Path | bytes | np.ndarray,
        camera: PinholeCamera | CameraIn | dict,
        prior: PosePrior | PriorIn | dict | None = None,
        top_k: int | None = None,
        top_k_prime: int | None = None,
        return_matches: bool = False,
        stream: StreamIn | dict | None = None,
    ) -> RelocalizeResponse:
        """Pose of one query image (robot key): a file path, PNG/JPEG bytes or an 8-bit gray or BGR array.

        ``stream``: name this frame in a robot's stream and join earlier ones (``FrameStream`` does)."""
        if isinstance(image, np.ndarray):
            part = ("query.png", encode_png(image))
        else:
            part = _file_part(image, "query.png")
        data = {"camera": _camera_json(camera)}
        if prior is not None:
            data["prior"] = _prior_json(prior)
        if top_k is not None or top_k_prime is not None or return_matches:
            data["options"] = RelocalizeOptions(
                top_k=top_k, top_k_prime=top_k_prime, return_matches=return_matches
            ).model_dump_json(exclude_none=True)
        if stream is not None:
            data["stream"] = stream.model_dump_json() if isinstance(stream, StreamIn) else json.dumps(stream)
        response = self._request("POST", f"/v1/maps/{map_id}/relocalize", files={"image": part}, data=data)
        return RelocalizeResponse.model_validate(response.json())


def _camera_json(camera: PinholeCamera | CameraIn | dict) -> str:
    if isinstance(camera, PinholeCamera):
        camera = CameraIn.from_camera(camera)
    return camera.model_dump_json() if isinstance(camera, CameraIn) else json.dumps(camera)


def _prior_json(prior: PosePrior | PriorIn | dict) -> str:
    if isinstance(prior, PosePrior):
        fields = {
            "position": np.asarray(prior.position, float).tolist(),
            "radius_m": prior.radius_m,
            "heading_deg": prior.heading_deg,
            "heading_tolerance_deg": prior.heading_tolerance_deg,
        }
        if prior.pose is not None:
            fields["pose"] = np.asarray(prior.pose, float).tolist()
        return json.dumps(fields)
    if isinstance(prior, PriorIn):
        return prior.model_dump_json(exclude_none=True)
    return json.dumps(prior)


class Tracker:
    """Streams images with the last localized pose (moved by odometry) as tracking prior; when the track is
    lost, the same image is resent as a global query with ``fallback_prior``."""

    def __init__(
        self,
        client: LidarRelocClient,
        map_id: str,
        camera: PinholeCamera | CameraIn | dict,
        radius_m: float = 3.0,
        heading_tolerance_deg: float = 15.0,
        fallback_prior: PosePrior | PriorIn | dict | None = None,
    ) -> None:
        self.client, self.map_id, self.camera = client, map_id, camera
        self.radius_m, self.heading_tolerance_deg = float(radius_m), float(heading_tolerance_deg)
        self.fallback_prior = fallback_prior
        self.pose: np.ndarray | None = (
            None  # T_map_camera of the last localized answer, moved by the odometry
        )
        self.n_tracked = self.n_lost = self.n_global = 0

    def reset(self) -> None:
        self.pose = None

    def localize(
        self, image: str | Path | bytes | np.ndarray, motion: np.ndarray | None = None
    ) -> RelocalizeResponse:
        """The answer for one image; ``motion``: 4x4 T_previous_current since the previous image, or None."""
        if self.pose is not None:
            guess = self.pose if motion is None else self.pose @ np.asarray(motion, np.float64)
            prior = PosePrior(
                guess[:3, 3].copy(), self.radius_m, None, self.heading_tolerance_deg, pose=guess
            )
            answer = self.client.relocalize(self.map_id, image, self.camera, prior)
            if answer.status == "localized":
                self.n_tracked += 1
                self.pose = answer.T_map_camera()
                return answer
            self.n_lost += 1
            self.pose = None
        answer = self.client.relocalize(self.map_id, image, self.camera, self.fallback_prior)
        self.n_global += 1
        self.pose = answer.T_map_camera() if answer.status == "localized" else None
        return answer


class FrameStream:
    """Multi-frame queries for a robot that streams: each image names its frame and joins the last
    ``n_frames - 1`` frames, with their relative poses from the robot's odometry; the service solves them
    as one generalized camera from the matches it kept of each (so an image is matched once)."""

    def __init__(
        self,
        client: LidarRelocClient,
        map_id: str,
        camera: PinholeCamera | CameraIn | dict,
        stream_id: str,
        n_frames: int = 5,
    ) -> None:
        if n_frames < 1:
            raise ValueError(f"n_frames must be at least 1, got {n_frames}")
        self.client, self.map_id, self.camera, self.stream_id = client, map_id, camera, stream_id
        self.n_frames = n_frames
        self.history: list[tuple[str, np.ndarray]] = []  # (frame name, T_odom_camera), oldest first
        self._count = 0

    def localize(
        self,
        image: str | Path | bytes | np.ndarray,
        T_odom_camera: np.ndarray,
        prior: PosePrior | PriorIn | dict | None = None,
    ) -> RelocalizeResponse:
        """The answer for one image; ``T_odom_camera``: the camera's pose in the robot's odometry frame."""
        T_odom_camera = np.asarray(T_odom_camera, np.float64)
        frame = f"{self._count:08d}"
        self._count += 1
        T_camera_odom = invert_pose(T_odom_camera)
        earlier = [
            {"frame": name, "T_ref_camera": (T_camera_odom @ T).tolist()}
            for name, T in reversed(self.history)
        ]
        answer = self.client.relocalize(
            self.map_id,
            image,
            self.camera,
            prior,
            stream={"id": self.stream_id, "frame": frame, "earlier": earlier},
        )
        keep = self.n_frames - 1  # the frames the next image joins
        self.history = (self.history + [(frame, T_odom_camera)])[-keep:] if keep else []
        return answer
