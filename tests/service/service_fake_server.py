"""Run `recon serve` on the stand-in library (benchmarks/bench_service.py --fake measures the service alone).

Usage: python service_fake_server.py [serve flags]; FAKE_DELAY=seconds makes each job that slow.
"""
import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(__file__))

import service_fakelib as fakelib  # noqa: E402


class _Patch:
    def setattr(self, obj, name, value):
        setattr(obj, name, value)


fakelib.install(_Patch())
fakelib.DELAY_S["value"] = float(os.environ.get("FAKE_DELAY", "0"))
os.environ["RECON_START_METHOD"] = "fork"

from service import serve_command  # noqa: E402

parser = argparse.ArgumentParser()
serve_command.register(parser.add_subparsers())
sys.exit(serve_command.serve(parser.parse_args(["serve", *sys.argv[1:]])))
