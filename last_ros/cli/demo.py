"""last-demo: the pipeline on a small default, end to end through the nodes.

The stages and what each reuses: experiment/demo.py, whose run(cfg) this
parses, runs and prints.
"""

from __future__ import annotations

import argparse
import sys

from ..experiment.config import DemoConfig
from ..options import add_dataclass_options, dataclass_from_args


def main(argv=None) -> int:
    from ..nodes.processes import stop_on_signals
    from ..runs import Stopped

    stop_on_signals()  # SIGTERM and SIGHUP end it as Ctrl-C does, its nodes stopped, from here on
    from ..experiment import demo

    ap = argparse.ArgumentParser(prog="last-demo", description=__doc__.split("\n\n")[0],
                                 epilog="\n\n".join(demo.__doc__.split("\n\n")[1:]),
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    add_dataclass_options(ap, DemoConfig)
    cfg = dataclass_from_args(DemoConfig, ap.parse_args(argv))
    try:
        print(demo.run(cfg).lines())
    except (Stopped, ValueError) as exc:  # a stage that could not finish (its own subclass), what it kept kept
        print(f"last-demo: {exc}", file=sys.stderr)
        return getattr(exc, "status", 2)
    except KeyboardInterrupt:  # every stage has stopped its nodes and kept its work by then
        from ..nodes.processes import interrupted_status

        print("last-demo: interrupted; the same command goes on from what is kept", file=sys.stderr)
        return interrupted_status()
    return 0


if __name__ == "__main__":
    sys.exit(main())
