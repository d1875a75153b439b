"""Where do a validation run's bad episodes go wrong? Pitch and speed of the worst episodes per task.

    python results/latent/stuck_starts.py RUN      # e.g. runs/cv100-val3 (validation tasks only)

Adapts RUN's meta-test tasks once with the carve-out's fit settings (fit_noise.py's first fit draw),
rolls out 20 episodes per task on one environment seed and prints, for each task's four worst
episodes and its best, the largest |root angle| in steps 0-29 and overall, and the mean forward speed
early and late, beside the task's data (its expert's largest start pitch, its gait speed). Session
25's reading is in results/latent/README.md.
"""

import sys

import numpy as np
from fit_noise import EPISODES, adapted, carve_out_learner

from pbomac.bounds.returns import episode_costs


def main(run: str) -> None:
    learner, state, bounds = carve_out_learner(run)
    tasks, ro = adapted(learner, state, 0, record=True)
    for i, t in enumerate(tasks):
        obs = ro.data[i].obs.reshape(EPISODES, -1, ro.data[i].obs.shape[-1])
        R = 1 - episode_costs(ro.returns[i], *bounds[t])
        data = learner.setup.dataset.tasks[t]
        pitch, speed = np.abs(data.obs[:, 1]), data.obs[:, 8]
        start, gait = np.max(pitch[data.step < 30]), np.mean(speed[data.step >= 50])
        print(f"task {t}: data start pitch max {start:.2f}, gait vel {gait:.2f}")
        for e in np.argsort(R)[:4]:
            p, v = np.abs(obs[e, :, 1]), obs[e, :, 8]
            print(
                f"   ep {e}: R {R[e]:.2f} pitch max(0-30) {p[:30].max():.2f} at {p[:30].argmax()} "
                f"max(all) {p.max():.2f} at {p.argmax()} vel mean(0-30) {v[:30].mean():.2f} "
                f"(100-200) {v[100:].mean():.2f} rootz min {obs[e, :, 0].min():.2f}"
            )
        good = np.argsort(R)[-1]
        p = np.abs(obs[good, :, 1])
        print(
            f"   best ep {good}: R {R[good]:.2f} pitch max(0-30) {p[:30].max():.2f} "
            f"vel(100-200) {obs[good, 100:, 8].mean():.2f}"
        )


if __name__ == "__main__":
    main(sys.argv[1])
