"""A small Controllable used by the control, CLI and CURVE tests."""
import json

from services.control import Setting


class Integrator:
    """A small Controllable: the MagAO-X t2wOffloader law cmd = gain*delta + (1 - leak)*cmd,
    applied by ``step`` only while the loop is closed."""

    settable = {"gain": Setting(float, 0.0, 2.0), "leak": Setting(float, 0.0, 1.0),
                "tc": Setting(int, 1, 100_000), "method": Setting(str, choices=("PL", "AL", "joint")),
                "verbose": Setting(bool)}

    def __init__(self, save_path):
        self.gain, self.leak, self.tc, self.method, self.verbose = 0.5, 0.0, 150, "AL", False
        self.loop = "open"
        self.cmd = 0.0
        self.save_path = save_path
        self.stop_requested = False

    def step(self, delta):
        if self.loop == "close":
            self.cmd = self.gain * delta + (1 - self.leak) * self.cmd

    def control_status(self):
        return {"loop": self.loop, "gain": self.gain, "leak": self.leak, "tc": self.tc,
                "method": self.method, "cmd": self.cmd}

    def control_loop(self, state):
        self.loop = state

    def control_set(self, key, value):
        if key == "method" and value == "joint" and self.tc < 10:
            raise ValueError("joint needs tc >= 10")
        setattr(self, key, value)

    def control_zero(self):
        self.cmd = 0.0

    def control_save(self):
        with open(self.save_path, "w") as f:
            json.dump(self.control_status(), f)

    def control_shutdown(self):
        self.stop_requested = True
