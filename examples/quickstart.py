"""Quickstart: move the stage from a script and print what each move did (ten lines)."""

import argparse

from backend.client import ConsoleClient

parser = argparse.ArgumentParser(description=__doc__)
parser.add_argument("url", nargs="?", default="http://127.0.0.1:8000", help="the console")
with ConsoleClient(parser.parse_args().url) as console:
    for target_um in (100.0, 250.0, 100.005):
        m = console.move(target_um=target_um)  # waits until the stage settles; raises if not
        print(f"{target_um} um: settled in {m['settle_s']:.3f} s, {m['final_error_nm']:+.0f} nm")
    print(console.state()["mode"], console.state()["position_um"], "um")
