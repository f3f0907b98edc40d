"""Scene text: facts -> teacher dialogue -> annotations -> frozen-encoder features.

    facts.py          SceneFacts of one window (history only)
    prompts/*.toml    the four-step dialogue and the single-turn variant, as data
    dialogue.py       messages, run_dialogue, section parsers, annotation fields
    driver_models.py  IDM (+CAH), MOBIL, gap acceptance, TTC/THW, urgency, motion models
    teachers/         get_teacher: analytic (offline default), openai, local
    agreement.py      a teacher's maneuvers vs the ground-truth labels (CLI)
    build_dataset.py  Highway-Text / Urban-Text JSONL (CLI)
    encoder.py, features.py, evaluate.py   Flax BERT encoder, feature cache, BERTScore

Importing this package loads only the light modules (numpy, no jax or torch).
"""

from cotdrive_jax.text.dialogue import (
    STEPS,
    DialogueResult,
    SectionError,
    annotation_maneuver,
    parse_annotation,
    parse_step,
    run_dialogue,
)
from cotdrive_jax.text.fact_types import SceneFacts
from cotdrive_jax.text.facts import facts_from_split, scene_facts

__all__ = ["STEPS", "DialogueResult", "SceneFacts", "SectionError", "annotation_maneuver",
           "facts_from_split", "parse_annotation", "parse_step", "run_dialogue",
           "scene_facts"]
