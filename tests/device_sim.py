"""A Modbus/TCP analog I/O module with the fin behind it, for the hardware driver's tests.

An independent Modbus implementation (PyPI pymodbus) serves the register map of finstack's
[hardware] config; the fin model of DESIGN.md section 4 (paper eqs. 1-5, with the optional
actuator lag and measurement noise) turns the two valve registers into the position register:

  holding registers valve_registers = [lower, upper]: volts = register / valve_counts_per_volt
  input register position_register: counts = round((z - position_offset_mm) / position_mm_per_count),
                                      signed 16-bit

Usage: device_sim.py --config FILE --port N --log FILE
  The config is overlaid on config/default.toml, as finstack reads it. Prints "READY <port>"
  once listening. SIGUSR1: go silent (no request is answered, and none received meanwhile is
  ever applied); SIGUSR2: answer again. SIGTERM/SIGINT: stop.
  The log has one line per event, CLOCK_MONOTONIC ns first:
    read,<t_ns>,<counts>            a position read answered
    write,<t_ns>,<lower>,<upper>    a valve write applied (register values)
    silent,<t_ns> / back,<t_ns>     the outage began / ended
"""

import argparse
import asyncio
import math
import os
import random
import signal
import sys
import time
import tomllib

from pymodbus.constants import ExcCodes
from pymodbus.server import ModbusTcpServer
from pymodbus.simulator import DataType, SimData, SimDevice

HERE = os.path.dirname(os.path.abspath(__file__))


def load_config(path):
    with open(os.path.join(HERE, "..", "config", "default.toml"), "rb") as f:
        cfg = tomllib.load(f)
    with open(path, "rb") as f:
        over = tomllib.load(f)
    for table, values in over.items():
        if isinstance(values, dict) and isinstance(cfg.get(table), dict):
            cfg[table].update(values)
        else:
            cfg[table] = values
    return cfg


def fn(spec, t):
    spec = {"offset": 0.0, "amplitude": 0.0, "wave": "sin", "omega_rad_s": 0.0, "phase_rad": 0.0, **spec}
    arg = spec["omega_rad_s"] * t + spec["phase_rad"]
    w = math.sin(arg) if spec["wave"] == "sin" else math.cos(arg)
    return spec["offset"] + spec["amplitude"] * w


class Fin:
    """Eq. (1) with |u| as magnitude and sign(u) as direction, as finstack's FinModel."""

    def __init__(self, plant):
        self.p = plant
        self.lag = plant["actuator_lag_s"]
        self.noise = plant["noise_std_mm"]
        self.rng = random.Random(plant["seed"])
        self.t0 = time.monotonic()
        self.last = self.t0
        self.u = 0.0
        self.u_eff = 0.0

    def advance(self):
        now = time.monotonic()
        dt, self.last = now - self.last, now
        if self.lag > 0.0:
            self.u_eff = self.u + (self.u_eff - self.u) * math.exp(-dt / self.lag)
        else:
            self.u_eff = self.u
        return now - self.t0

    def z_mm(self):
        t = self.advance()
        p, u = self.p, self.u_eff
        a = abs(u)
        s, l = p["s_mm"], p["L_mm"]
        theta = math.radians(fn(p["f_theta_deg"], t) * a)
        psi = math.radians(180.0 + fn(p["f_psi_deg"], t) * a)
        s1, s2 = fn(p["f_s1_mm"], t) * a, fn(p["f_s2_mm"], t) * a
        if s < l:
            zbar = (s + s1 * s / l) * math.sin(theta)
        elif s < 2 * l:
            zbar = (l + s1) * math.sin(theta) + (s - l) * (1 + s2 / l) * math.sin(psi - theta)
        else:
            zbar = (l + s1) * math.sin(theta) + (s - l + s2) * math.sin(psi - theta)
        sign = (u > 0) - (u < 0)
        z = fn(p["f_mm"], t) + sign * zbar
        return z + (self.rng.gauss(0.0, self.noise) if self.noise > 0 else 0.0)


async def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", required=True)
    ap.add_argument("--port", type=int, required=True)
    ap.add_argument("--log", required=True)
    args = ap.parse_args()
    cfg = load_config(args.config)
    hw, fin = cfg["hardware"], Fin(cfg["plant"])
    lower_reg, upper_reg = hw["valve_registers"]
    first = min(lower_reg, upper_reg)
    pos_reg = hw["position_register"]
    log = open(args.log, "w", buffering=1)
    state = {"silent": False, "epoch": 0}

    def event(*fields):
        log.write(",".join(str(f) for f in (fields[0], time.monotonic_ns(), *fields[1:])) + "\n")

    async def action(func_code, start_address, address, count, registers, set_values):
        epoch = state["epoch"]
        if state["silent"]:
            while state["silent"]:
                await asyncio.sleep(0.002)
        if state["epoch"] != epoch or state["silent"]:
            # Received during the outage: never applied (the answer goes nowhere).
            return ExcCodes.DEVICE_BUSY
        if func_code == 4 and address <= pos_reg < address + count:
            z = fin.z_mm()
            counts = round((z - hw["position_offset_mm"]) / hw["position_mm_per_count"])
            counts = max(-32768, min(32767, counts))
            registers[pos_reg - start_address] = counts & 0xFFFF
            event("read", counts)
        elif func_code == 16 and set_values is not None:
            values = dict(zip(range(address, address + count), set_values))
            if lower_reg in values and upper_reg in values:
                fin.advance()
                lower, upper = values[lower_reg], values[upper_reg]
                fin.u = (lower - upper) / hw["valve_counts_per_volt"]
                event("write", lower, upper)
        return None

    def silence(*_):
        state["silent"], state["epoch"] = True, state["epoch"] + 1
        event("silent")

    def back(*_):
        state["silent"], state["epoch"] = False, state["epoch"] + 1
        event("back")

    blocks = (
        [SimData(0, values=False, datatype=DataType.BITS)],
        [SimData(0, values=False, datatype=DataType.BITS)],
        [SimData(first, count=2, values=0, datatype=DataType.REGISTERS)],
        [SimData(pos_reg, count=1, values=0, datatype=DataType.REGISTERS)],
    )
    device = SimDevice(id=hw["unit_id"], simdata=blocks, action=action)
    server = ModbusTcpServer(device, address=("127.0.0.1", args.port))
    loop = asyncio.get_running_loop()
    loop.add_signal_handler(signal.SIGUSR1, silence)
    loop.add_signal_handler(signal.SIGUSR2, back)
    stop = asyncio.Event()
    loop.add_signal_handler(signal.SIGTERM, stop.set)
    loop.add_signal_handler(signal.SIGINT, stop.set)
    await server.serve_forever(background=True)
    print(f"READY {args.port}", flush=True)
    await stop.wait()
    await server.shutdown()
    log.close()


if __name__ == "__main__":
    try:
        asyncio.run(main())
    except KeyboardInterrupt:
        sys.exit(0)
