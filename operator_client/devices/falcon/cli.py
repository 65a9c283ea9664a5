"""``mmt falcon probe | home | test``: find, home and try a Novint Falcon.

* ``probe`` lists the Falcons on the USB bus and whether each can be opened
  and runs its firmware; when access is denied it explains the udev rule
  that ships with mmt. Exit status 0 if a usable Falcon was found, 1 if none.
* ``home`` opens the Falcon (uploading the firmware if it is not running)
  and waits until all three axes are homed, with a status line.
* ``test`` homes, then prints the position at 10 Hz and applies a gentle
  centring spring (``--stiffness`` N/m, at most ``--max-force`` N).

``--emulated`` runs ``home`` / ``test`` against the emulated Falcon (its hand
homes it, then moves around), to try the commands without the hardware.
Errors print one line (exit status 1; 2 for bad arguments), never a traceback.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from typing import Any

import numpy as np

from operator_client.devices.base import DeviceConfigError, DeviceError


def _fail(command: str, exc: BaseException, status: int = 1) -> int:
    print(f"mmt falcon {command}: {exc}", file=sys.stderr)
    return status


def _open_device(args: argparse.Namespace) -> Any:
    from operator_client.devices.falcon import firmware as fw
    from operator_client.devices.falcon.device import FalconDevice

    # a named file is read (and checked) up front, even if the firmware turns out to run
    firmware = fw.read_firmware_file(args.firmware) if args.firmware else None
    if args.emulated:
        from operator_client.devices.falcon.emulator import (
            EmulatedFalcon,
            dummy_firmware,
            homing_then,
        )
        from operator_client.devices.sim import Trajectory

        blob = firmware or dummy_firmware()
        # after homing, the hand wanders through the workspace and comes back
        wander = Trajectory(
            [
                (0.0, (0.0, 0.0, 0.0)),
                (1.0, (0.02, 0.0, 0.01)),
                (2.0, (0.0, 0.02, -0.01)),
                (3.0, (-0.02, 0.0, 0.0)),
                (4.0, (0.0, 0.0, 0.0)),
            ],
            "wander",
            periodic=True,
        )
        transport = EmulatedFalcon(hand=homing_then(wander), firmware=blob)
        device = FalconDevice(transport, blob, log=_log)
    else:
        device = FalconDevice(None, firmware, index=args.index, serial=args.serial, log=_log)
    device.open()
    return device


def _log(msg: str) -> None:
    print(f"falcon: {msg}", file=sys.stderr, flush=True)


def _home(device: Any, timeout: float) -> bool:
    last = [0.0]

    def status(dev: Any) -> None:
        now = time.perf_counter()
        if now - last[0] >= 0.5:
            last[0] = now
            flags = "".join("x" if dev.homed_flags & (0x10 << j) else "-" for j in range(3))
            print(f"  homing: axes [{flags}] (LEDs red until all three are homed)", flush=True)

    return device.wait_homed(timeout, 0.001, status)


def cmd_probe(args: argparse.Namespace) -> int:
    from operator_client.devices.falcon import comm
    from operator_client.devices.falcon import firmware as fw

    try:
        found = comm.find_falcons()
    except DeviceError as exc:
        return _fail("probe", exc)
    if not found:
        print(
            "no Novint Falcon found on USB (looked for 0403:cb48): plug in its USB cable and "
            "power supply, then try again"
        )
        return 1
    usable = 0
    for i, info in enumerate(found):
        print(f"[{i}] {info}")
        if info.problem:
            _explain(info.problem)
            continue
        try:
            transport = comm.FtdiTransport(index=i)
        except comm.FalconAccessError:
            _explain("access denied")
            continue
        except DeviceError as exc:
            print(f"    cannot open: {exc}")
            continue
        try:
            fw.enter_normal_mode(transport)
            running = fw.firmware_loaded(transport)
            print(
                "    firmware: running"
                if running
                else "    firmware: not loaded (normal after power-up; 'mmt falcon home "
                "--firmware FILE' uploads it)"
            )
            usable += 1
        except DeviceError as exc:
            print(f"    cannot talk to it: {exc}")
        finally:
            transport.close()
    return 0 if usable else 1


def _explain(problem: str) -> None:
    from operator_client.devices.falcon import comm

    print(f"    cannot open it: {problem.split(':')[0]}")
    print("    Linux gives USB devices to root only unless a udev rule says otherwise; mmt")
    print(f"    ships one for the Falcon ({comm.UDEV_RULES_FILE}):")
    for line in comm.udev_rules_text().splitlines():
        if line and not line.startswith("#"):
            print(f"      {line}")
    print("    install it and replug the Falcon:")
    print(f"      sudo cp {comm.udev_rules_path()} /etc/udev/rules.d/")
    print("      sudo udevadm control --reload-rules && sudo udevadm trigger")
    print('      sudo usermod -aG plugdev "$USER"   # then log out and back in')


def cmd_home(args: argparse.Namespace) -> int:
    try:
        device = _open_device(args)
    except DeviceConfigError as exc:
        return _fail("home", exc, 2)
    except DeviceError as exc:
        return _fail("home", exc)
    try:
        print("pull the grip all the way out towards you, then push it straight back in")
        if not _home(device, args.timeout):
            return _fail("home", f"not homed within {args.timeout:g} s")
        print("homed: all three axes (LEDs green)")
        return 0
    except DeviceError as exc:
        return _fail("home", exc)
    finally:
        device.close()


def cmd_test(args: argparse.Namespace) -> int:
    for name in ("stiffness", "max_force", "duration"):
        v = getattr(args, name)
        if v is not None and not (math.isfinite(v) and v > 0):
            return _fail("test", f"--{name.replace('_', '-')}: must be a number > 0", 2)
    if args.max_force > 8.0:
        return _fail("test", "--max-force: at most 8 N (the Falcon's maximum)", 2)
    try:
        device = _open_device(args)
    except DeviceConfigError as exc:
        return _fail("test", exc, 2)
    except DeviceError as exc:
        return _fail("test", exc)
    try:
        if not device.homed:
            print("pull the grip all the way out towards you, then push it straight back in")
            if not _home(device, args.timeout):
                return _fail("test", f"not homed within {args.timeout:g} s")
        print(
            f"homed; centring spring {args.stiffness:g} N/m (at most {args.max_force:g} N); "
            "Ctrl-C to stop"
        )
        print("    t s      x mm     y mm     z mm    |F| N  buttons")
        start = time.perf_counter()
        next_print = start
        force = np.zeros(3)
        while args.duration is None or time.perf_counter() - start < args.duration:
            state = device.read()
            force[:] = -args.stiffness * state.position
            magnitude = float(np.linalg.norm(force))
            if magnitude > args.max_force:
                force *= args.max_force / magnitude
            device.set_force(force)
            now = time.perf_counter()
            if now >= next_print:
                next_print += 0.1
                x, y, z = state.position * 1e3
                print(
                    f"{now - start:7.1f}  {x:8.2f} {y:8.2f} {z:8.2f}  {np.linalg.norm(force):7.2f}"
                    f"  {state.buttons:04b}",
                    flush=True,
                )
            time.sleep(0.001)
        return 0
    except KeyboardInterrupt:
        return 0
    except DeviceError as exc:
        return _fail("test", exc)
    finally:
        device.close()


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser(
        "falcon",
        help="Novint Falcon: probe, home, test (udev rule, firmware upload, homing)",
        description="Find, home and try a Novint Falcon without Novint's SDK. The firmware "
        "(Novint's, not shipped with mmt) is uploaded after every power-up from --firmware "
        "FILE or $MMT_FALCON_FIRMWARE; see README 'Novint Falcon'.",
    )
    falcon_sub = parser.add_subparsers(dest="falcon_command", metavar="COMMAND", required=True)

    p = falcon_sub.add_parser(
        "probe",
        help="list connected Falcons (and explain the udev rule if access is denied)",
        description="List the Falcons on USB, whether each can be opened and whether its "
        "firmware runs. Exit status 0 if a usable Falcon was found, 1 if not.",
    )
    p.set_defaults(func=cmd_probe)

    def common(q: argparse.ArgumentParser) -> None:
        q.add_argument("--firmware", metavar="FILE", help="firmware blob to upload if needed")
        q.add_argument("--index", type=int, default=0, help="which Falcon (probe order)")
        q.add_argument("--serial", help="pick the Falcon by its FTDI serial number")
        q.add_argument(
            "--emulated", action="store_true", help="use the emulated Falcon (no hardware)"
        )
        q.add_argument(
            "--timeout", type=float, default=120.0, metavar="S", help="homing time limit"
        )

    p = falcon_sub.add_parser("home", help="upload the firmware if needed and home the Falcon")
    common(p)
    p.set_defaults(func=cmd_home)

    p = falcon_sub.add_parser(
        "test", help="home, then print the position at 10 Hz with a gentle centring spring"
    )
    common(p)
    p.add_argument("--stiffness", type=float, default=100.0, metavar="N/M")
    p.add_argument("--max-force", type=float, default=2.0, metavar="N")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    p.set_defaults(func=cmd_test)
