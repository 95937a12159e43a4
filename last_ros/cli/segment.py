"""last-segment: the initial segmentation of recorded demonstrations (paper Sec. 4.1).

Reads bags, cuts each demonstration into pieces of 1 to 5 actions with a
description each, and stores them beside each bag under a name
(`<bag>/segmentation/<name>.jsonl`). A run resumes where an earlier one with
the same settings stopped, and refuses to add to one made with other settings.

    last-segment data/demos                                   # offline rules
    last-segment data/demos --rules subtasks                  # whole subtasks, no 5-action cap (a study)
    OPENAI_API_KEY=... last-segment data/demos --backend llm --base-url https://api.openai.com/v1 --model gpt-4o
    last-segment data/demos --backend llm --base-url http://localhost:11434/v1 --model llama3   # Ollama
"""

from __future__ import annotations

import argparse
import sys


def parse_args(argv=None):
    from ..options import RunFlags, add_dataclass_options
    from ..segment.config import SegmentConfig
    from ..segment.llm import LLMConfig

    ap = argparse.ArgumentParser(prog="last-segment", description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__.split("\n\n", 2)[2])
    add_dataclass_options(ap, SegmentConfig, skip=("llm",))
    llm = ap.add_argument_group("llm backend (any OpenAI-compatible chat-completions endpoint)")
    add_dataclass_options(llm, LLMConfig)
    add_dataclass_options(ap, RunFlags)
    return ap, ap.parse_args(argv)


def main(argv=None) -> int:
    from ..options import RunFlags, dataclass_from_args
    from ..segment.config import SegmentConfig
    from ..segment.llm import LLMConfig
    from ..data.segmenting import SegmentStopped, run

    ap, args = parse_args(argv)
    llm = dataclass_from_args(LLMConfig, args)
    cfg = dataclass_from_args(SegmentConfig, args, llm=llm)
    try:
        cfg.check()  # before any bag is read or any request sent
    except ValueError as exc:
        ap.error(str(exc))
    try:
        result = run(cfg, progress=dataclass_from_args(RunFlags, args).progress)
    except SegmentStopped as exc:
        print(f"\nlast-segment: {exc}", file=sys.stderr)
        return exc.status
    except KeyboardInterrupt:
        print("\ninterrupted: the episodes done so far are kept; run again to resume", file=sys.stderr)
        return 130
    print()
    print(result.lines())
    if result.refused:
        print(f"last-segment: {result.refused}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
