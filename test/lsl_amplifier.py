"""A real Lab Streaming Layer outlet standing in for an EMG amplifier (the person tests)."""

import threading
import uuid

import numpy as np


class Amplifier:
    """An EMG amplifier's LSL outlet: ``channels`` channels of Gaussian noise (V) at ``rate``
    Hz, its sd ``rest_sd`` plus ``burst_sd`` in bursts (0.8 s on, 0.8 s off), so that the
    calibrations see rest and contraction and the limb gets bursts; pushed in real time, in
    chunks of ``chunk``. Every sample sent is kept, in order (``sent``, one array per push,
    samples x channels)."""

    def __init__(self, channels: int = 1, rate: float = 1500.0, *, rest_sd: float = 20e-6,
                 burst_sd: float = 200e-6, seed: int = 3, chunk: int = 10):
        import pylsl
        self.pylsl, self.rate, self.channels = pylsl, rate, channels
        self.rest_sd, self.burst_sd = rest_sd, burst_sd
        self.name = f'nms-amp-{uuid.uuid4().hex[:8]}'
        info = pylsl.StreamInfo(self.name, 'EMG', channels, rate, 'float32',
                                f'src-{self.name}')
        self.outlet = pylsl.StreamOutlet(info, chunk_size=chunk)
        self.rng = np.random.default_rng(seed)
        self.sent: list = []
        self.stop = threading.Event()
        self.t0 = pylsl.local_clock()
        self.n = 0
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        while not self.stop.is_set():
            due = int((self.pylsl.local_clock() - self.t0) * self.rate)
            if due > self.n:
                i = np.arange(self.n, due)
                sd = self.rest_sd + self.burst_sd * ((i / self.rate) % 1.6 >= 0.8)
                x = (sd[:, None] * self.rng.standard_normal((len(i), self.channels)))
                x = x.astype(np.float32)
                self.outlet.push_chunk(x, self.t0 + (due - 1) / self.rate)
                self.sent.append(x)
                self.n = due
            self.stop.wait(0.005)

    def close(self):
        self.stop.set()
        self.thread.join(5.0)
