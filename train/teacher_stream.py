"""Teacher rays as a numbered stream, rendered ahead of the student by a background thread.

``TeacherStream.chunk(i)`` draws camera poses (online view sampling, or training cameras), picks
random pixels of them and renders them with the teacher. Chunk i depends only on (seed, rank, i),
never on timing, so a run that consumes chunks in order is deterministic per seed however fast the
teacher thread happens to be, and a resumed run continues the stream at the chunk it had reached.

``TeacherWorker`` renders chunks i, i+1, ... in a daemon thread into a bounded queue. torch
releases the GIL inside its kernels, so the teacher and the student step run at the same time; the
worker sets its own (thread-local) torch thread count so the two do not oversubscribe the cores.
The worker stops when asked (``stop``, also on exceptions and SIGTERM in the trainer), and an
exception inside it is re-raised in the consumer by ``get``.
"""

from __future__ import annotations

import queue
import threading
import time
from dataclasses import dataclass

import torch
from torch import Tensor

from nerdf.train.view_sampling import make_sampler, sample_rays


def teacher_device(teacher) -> torch.device:
    """Where a teacher's parameters live (the CPU for parameter-free analytic fields)."""
    if isinstance(teacher, torch.nn.Module):
        for tensor in teacher.parameters():
            return tensor.device
    return torch.device("cpu")


@dataclass
class TeacherChunk:
    """One render of the teacher: n rays and what the student is trained to match.

    Attributes:
        index: position in the stream.
        rays_o, rays_d, rgb: [n, 3]; s, sigma: [n, M] teacher sample positions and densities
        (a strided subset of the teacher's samples, M = vdc_samples).
        seconds: the render's wall time (the teacher's share of the run).
    """

    index: int
    rays_o: Tensor
    rays_d: Tensor
    rgb: Tensor
    s: Tensor
    sigma: Tensor
    seconds: float


class TeacherStream:
    """Numbered chunks of teacher rays; chunk i is a pure function of (seed, rank, i).

    Args:
        teacher: ``render(rays_o, rays_d) -> TeacherRender`` (train/teachers.py).
        train_cameras: the training cameras (OVS is fitted to these only).
        rig: 'forward' or 'orbit' (which OVS sampler).
        rays_per_chunk, poses_per_chunk: rays of a chunk and the poses they are spread over.
        vdc_samples: teacher samples kept per ray (a strided subset).
        ovs: draw new poses (True) or use training cameras (False).
    """

    def __init__(self, teacher, train_cameras: list, rig: str, rays_per_chunk: int,
                 poses_per_chunk: int, vdc_samples: int, ovs: bool = True, seed: int = 0,
                 rank: int = 0) -> None:
        self.teacher = teacher
        self.cameras = train_cameras
        self.sampler = make_sampler(train_cameras, rig) if ovs else None
        self.rays_per_chunk = int(rays_per_chunk)
        self.poses_per_chunk = max(1, min(int(poses_per_chunk), self.rays_per_chunk))
        self.vdc_samples = int(vdc_samples)
        self.seed, self.rank = int(seed), int(rank)

    def generator(self, index: int) -> torch.Generator:
        # A distinct, reproducible stream per (seed, rank, chunk).
        return torch.Generator().manual_seed((self.seed * 1_000_003 + self.rank) * 1_000_033 + index)

    def _pose(self, generator: torch.Generator):
        if self.sampler is not None:
            return self.sampler.template, self.sampler.sample(generator)
        i = int(torch.randint(len(self.cameras), (1,), generator=generator))
        return self.cameras[i], self.cameras[i].c2w

    def chunk(self, index: int) -> TeacherChunk:
        start = time.perf_counter()
        generator = self.generator(index)
        n, k = self.rays_per_chunk, self.poses_per_chunk
        # Rays from several poses: a single viewpoint per batch biases every gradient.
        counts = [n // k + (i < n % k) for i in range(k)]
        parts = [sample_rays(*self._pose(generator), c, generator) for c in counts]
        rays_o = torch.cat([p[0] for p in parts])
        rays_d = torch.cat([p[1] for p in parts])
        device = teacher_device(self.teacher)
        with torch.no_grad():
            target = self.teacher.render(rays_o.to(device), rays_d.to(device))
        s, sigma = strided(target.s.cpu(), target.sigma_s.cpu(), self.vdc_samples)
        return TeacherChunk(index, rays_o, rays_d, target.rgb.float().cpu(), s, sigma,
                            time.perf_counter() - start)


def strided(s: Tensor, sigma: Tensor, vdc_samples: int) -> tuple[Tensor, Tensor]:
    """Keep every k-th of the teacher's M samples, k = M // vdc_samples, at most vdc_samples."""
    stride = max(1, s.shape[1] // max(1, vdc_samples))
    return s[:, ::stride][:, :vdc_samples].float(), sigma[:, ::stride][:, :vdc_samples].float()


class TeacherWorker:
    """Renders ``stream.chunk(first), chunk(first + 1), ...`` in a background thread.

    Args:
        ahead: chunks rendered ahead of the consumer (the queue bound: memory stays bounded).
        threads: torch threads of the worker thread (thread-local; None keeps torch's default).
    """

    def __init__(self, stream: TeacherStream, first: int = 0, ahead: int = 4,
                 threads: int | None = 1) -> None:
        self.stream = stream
        self.next_index = int(first)        # the next chunk the consumer will get
        self._queue: queue.Queue = queue.Queue(maxsize=max(1, int(ahead)))
        self._stop = threading.Event()
        self._threads = threads
        self.busy_seconds = 0.0             # time spent rendering (the teacher's share)
        self.wait_seconds = 0.0             # time the consumer waited for a chunk
        self._thread = threading.Thread(target=self._run, args=(int(first),),
                                        name="nerdf-teacher", daemon=True)
        self._thread.start()

    def _run(self, index: int) -> None:
        if self._threads:
            torch.set_num_threads(int(self._threads))
        while not self._stop.is_set():
            try:
                item = self.stream.chunk(index)
            except BaseException as err:  # handed to the consumer, which re-raises it
                item = err
            while not self._stop.is_set():
                try:
                    self._queue.put(item, timeout=0.1)
                    break
                except queue.Full:
                    continue
            if isinstance(item, BaseException):
                return
            index += 1

    def get(self, block: bool = True) -> TeacherChunk | None:
        """The next chunk in stream order (None if ``block`` is False and none is ready)."""
        start = time.perf_counter()
        while True:
            try:
                item = self._queue.get(timeout=0.1) if block else self._queue.get_nowait()
                break
            except queue.Empty:
                if not block:
                    return None
                if not self._thread.is_alive():
                    raise RuntimeError("the teacher worker thread stopped unexpectedly")
        self.wait_seconds += time.perf_counter() - start if block else 0.0
        if isinstance(item, BaseException):
            raise item
        assert item.index == self.next_index, (item.index, self.next_index)
        self.next_index += 1
        self.busy_seconds += item.seconds
        return item

    def stop(self, timeout: float = 10.0) -> None:
        """Ask the thread to finish and wait for it (it finishes its current render first)."""
        self._stop.set()
        self._thread.join(timeout)
