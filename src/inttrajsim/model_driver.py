"""The learned driver of the closed loop: a trained model behind the Driver interface.

The closed loop (:mod:`.closed_loop`) calls :meth:`ModelDriver.predict` every step with the
live scene: every vehicle inside the study area with its last :attr:`history_steps` positions
there (NaN before it entered, i.e. exactly the Recording's view that training saw), its heading,
movement code, the signal state string, and which vehicles the driver moves. The driver
map-matches the current positions (as the Recording's annotation does), tracks each vehicle's
signal link from step to step (:func:`.features.carry_links`: the loop shows it every step of
every scene, from each vehicle's entry), builds the features of the controlled vehicles with the
same builder as training, and returns the first step of the predicted future: the most likely
mode's mean, or with ``sample`` a draw from the mixture.
"""

from __future__ import annotations

import hashlib
import time
from pathlib import Path

import numpy as np
import torch

from .closed_loop import LiveScene
from .features import (WINDOW, FeatureMap, Features, Scene, build_features, carry_links,
                       observed_links)
from .intersection_map import IntersectionMap
from .models import to_batch
from .train import load_checkpoint


class ModelDriver:
    """Drives the controlled vehicles with the model of a checkpoint (``best.pt``)."""

    history_steps = WINDOW
    moves_vehicles = True

    def __init__(self, checkpoint: str | Path, imap: IntersectionMap, name: str,
                 sample: bool = False, seed: int = 0, device: str = "cpu") -> None:
        self.model, ckpt = load_checkpoint(checkpoint, expected_model=name, device=device)
        self.name = name
        self.checkpoint_sha256 = hashlib.sha256(Path(checkpoint).read_bytes()).hexdigest()
        self.imap, self.fmap = imap, FeatureMap.from_map(imap)
        self.sample = sample
        self.device = self.model.latent.head.weight.device
        self.generator = torch.Generator(device=self.device).manual_seed(seed)
        self._links: dict[str, tuple[int, bool]] = {}
        #: Seconds spent building features and running the model (the closed-loop benchmark).
        self.timing_s = {"features": 0.0, "model": 0.0}

    def features(self, scene: LiveScene) -> tuple[Features, np.ndarray]:
        """Track the links of every scene vehicle one step on; the controlled ones' features.

        Returns the features and the current positions (n_controlled, 2) of the controlled
        vehicles, in the scene's order.
        """
        history = np.asarray(scene.history, dtype=np.float64)
        valid = np.isfinite(history).all(axis=-1)
        positions = np.where(valid[..., None], history, 0.0)
        movement = scene.movement
        current = positions[:, -1]
        match = self.imap.match(current, scene.heading, movement)
        observed, on_exit = observed_links(self.fmap, match.lane_index, match.in_junction,
                                           movement)
        previous = [self._links.get(v, (-1, False)) for v in scene.vehicle_ids]
        link, reached = carry_links(observed, on_exit,
                                    np.array([p[0] for p in previous], dtype=np.int64),
                                    np.array([p[1] for p in previous], dtype=bool))
        # Vehicles that left the scene are forgotten: a vehicle is in every scene until it leaves.
        self._links = {v: (int(k), bool(r)) for v, k, r in zip(scene.vehicle_ids, link, reached)}
        actors = np.flatnonzero(scene.controlled)
        live = Scene.single(positions, valid, movement, link, reached, scene.signal_state)
        return build_features(self.fmap, live, actors), current[actors]

    def predict(self, scene: LiveScene) -> np.ndarray:
        """Next positions (n_controlled, 2) of the controlled vehicles."""
        start = time.perf_counter()
        feats, current = self.features(scene)
        built = time.perf_counter()
        self.timing_s["features"] += built - start
        if len(current) == 0:
            return np.empty((0, 2))
        batch = to_batch(feats, self.device)
        with torch.inference_mode():  # the loop uses the first step only: decode just that
            future = (self.model.sample(batch, self.generator, steps=1) if self.sample
                      else self.model.most_likely(batch, steps=1))
        nxt = current + future[:, 0].double().cpu().numpy()
        self.timing_s["model"] += time.perf_counter() - built
        return nxt
