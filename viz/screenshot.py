"""Headless screenshots of a recording (for the README and for looking at a recording without a display).

    python -m viz.screenshot episode-00000.rrd docs/recording.png --time 42.5

Starts the viewer of the installed rerun-sdk headless, bound to 127.0.0.1 only (`rerun --headless --bind
127.0.0.1 --port P`), opens the file through rerun.experimental.ViewerClient, moves the time cursor, waits for
the data to load and saves a screenshot of the whole viewer. Needs a Vulkan driver; without a GPU Mesa's
software rasteriser works (`apt-get install -y mesa-vulkan-drivers libvulkan1`; WGPU_BACKEND=vulkan).
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path


def take_screenshot(rrd, png, time_s: float | None = None, window_size: str = "1200x800", port: int = 9877,
                    settle_s: float = 3.0, timeout_s: float = 60.0) -> Path:
    """Write a PNG of the viewer showing `rrd` (at `time_s` seconds on the "time" timeline if given)."""
    from rerun.experimental import ViewerClient

    rrd, png = Path(rrd).resolve(), Path(png).resolve()
    png.parent.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "WGPU_BACKEND": os.environ.get("WGPU_BACKEND", "vulkan"),
           "RUST_LOG": os.environ.get("RUST_LOG", "error")}  # error only: no info/warning toasts in the picture
    viewer = subprocess.Popen([sys.executable, "-m", "rerun", "--headless", "--bind", "127.0.0.1", "--port",
                               str(port), "--window-size", window_size], env=env, stdout=subprocess.DEVNULL,
                              stderr=subprocess.PIPE, start_new_session=True)  # own group: `python -m rerun` runs
    # the viewer binary as a child process, and both must go when we are done
    try:
        client = None
        deadline = time.monotonic() + timeout_s
        while client is None:
            if viewer.poll() is not None:
                raise RuntimeError(f"the headless viewer exited: {viewer.stderr.read().decode()[-2000:]}")
            try:
                client = ViewerClient.connect(f"rerun+http://127.0.0.1:{port}/proxy")
                client.get_state()
            except Exception:  # noqa: BLE001 - not listening yet
                client = None
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.3)
        client.open(str(rrd))
        time.sleep(settle_s)
        if time_s is not None:
            client.set_time("time", duration=float(time_s), play_state="paused")
        time.sleep(settle_s)
        client.save_screenshot(str(png))
    finally:
        _stop_group(viewer)
    return png


def _stop_group(process) -> None:
    """Terminate the viewer's process group (the wrapper and the viewer binary it started)."""
    import signal

    for sig, wait_s in ((signal.SIGTERM, 10), (signal.SIGKILL, 5)):
        try:
            os.killpg(process.pid, sig)
        except ProcessLookupError:
            return
        try:
            process.wait(timeout=wait_s)
            return
        except subprocess.TimeoutExpired:
            continue


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("rrd")
    parser.add_argument("png")
    parser.add_argument("--time", type=float, default=None, help="time cursor [s] (default: the viewer's)")
    parser.add_argument("--window-size", default="1200x800")
    parser.add_argument("--port", type=int, default=9877)
    args = parser.parse_args(argv)
    print(take_screenshot(args.rrd, args.png, args.time, args.window_size, args.port))
    return 0


if __name__ == "__main__":
    sys.exit(main())
