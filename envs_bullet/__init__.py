"""Safety-Gym-style tasks in PyBullet with the Gymnasium API."""
