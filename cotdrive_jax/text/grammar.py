"""A GBNF grammar (llama.cpp's constrained decoding) for the single-turn annotation.

    from cotdrive_jax.text.grammar import annotation_gbnf
    extra_body = {"grammar": annotation_gbnf((1, 2, 3))}   # the openai teacher's option

A small local model (SmolLM2-135M) rarely follows the annotation's fixed layout on its
own; under this grammar every answer it gives parses with `dialogue.parse_annotation`
(fields in order, one line each, Risk a level, Maneuver `lateral=..., longitudinal=...`,
Future exactly at `horizons`). The free-text parts are bounded (`words` words of at most
`word_chars` characters), so an answer always fits a modest max_tokens. Only the no-CoT
request (`build_dataset --no-cot`) has one fixed layout; the CoT steps' answers would
each need their own grammar.

    python -m cotdrive_jax.text.grammar --horizons 1 2 3 > annotation.gbnf
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence

from cotdrive_jax.data.tasks import LATERAL, LONGITUDINAL
from cotdrive_jax.text.dialogue import RISK_LEVELS


def _alternatives(words: Sequence[str]) -> str:
    return "(" + " | ".join(f'"{w}"' for w in words) + ")"


def annotation_gbnf(horizons: Sequence[int], *, words: int = 14, word_chars: int = 14) -> str:
    """GBNF for `Scene: ...` to `Summary: ...` with the Future at these horizons (s)."""
    horizons = [int(h) for h in horizons]
    if not horizons or min(horizons) < 1:
        raise ValueError(f"horizons must be whole seconds >= 1, got {horizons!r}")
    if words < 1 or word_chars < 1:
        raise ValueError("words and word_chars must be >= 1")
    future = ' "; " '.join(f'"{h}s (" num ", " num ")"' for h in horizons)
    return "\n".join((
        'root ::= "Scene: " text "\\n" "Interaction: " text "\\n" "Risk: " risk "; " text '
        '"\\n" "Maneuver: lateral=" lat ", longitudinal=" lon "\\n" "Future: " future '
        '"\\n" "Summary: " text',
        f"risk ::= {_alternatives(RISK_LEVELS)}",
        f"lat ::= {_alternatives(LATERAL)}",
        f"lon ::= {_alternatives(LONGITUDINAL)}",
        f"future ::= {future}",
        'num ::= "-"? [0-9] [0-9]? [0-9]? "." [0-9]',
        f'text ::= word (" " word){{0,{words - 1}}}',
        # No ':' (a line like "Risk: ..." must never appear inside another field).
        f"word ::= [a-zA-Z0-9.,;%()'/+-]{{1,{word_chars}}}",
    )) + "\n"


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--horizons", type=int, nargs="+", required=True,
                   help="whole seconds of the Future field, e.g. 1 2 3 4 5")
    p.add_argument("--words", type=int, default=14, help="most words per free-text field")
    args = p.parse_args(argv)
    print(annotation_gbnf(args.horizons, words=args.words), end="")


if __name__ == "__main__":
    main()
