"""Identify the Lorenz system (σ = 10, ρ = 28, β = 3) from 5 s of samples at 1 kHz."""

from __future__ import annotations

import numpy as np

from client.systems import get_system
from service.engine import WyNDAObserver


def main() -> None:
    lorenz = get_system("lorenz")
    traj = lorenz.simulate(seed=0)
    lib, dt = traj.library, traj.dt
    n, p = lib.n_states, lib.n_params
    Psi = lib.psi_batch(traj.y, dt=dt)
    observer = WyNDAObserver(
        n, p, 0.995, 0.999, 0.1 * np.eye(n), 0.1 / dt**2 * np.eye(p), np.eye(n), np.eye(n),
        traj.x[0], np.zeros(p),
    )
    history = observer.run(traj.y, Psi)
    theta = history.theta_hat[-1]
    for name, value in lorenz.physical_from_theta(theta).items():
        print(f"{name:>6} = {value:8.4f}   (true {lorenz.physical[name]})")
    print("\n".join(lib.equations_text(theta, threshold=0.05)))
    print("health:", "ok" if observer.health().ok else observer.health().problems)


if __name__ == "__main__":
    main()
