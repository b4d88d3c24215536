"""Evolutionary Adaptation of cost weights by a vision-language model watching the hand.

adapt.py (the loop, checkpoints, resume), providers.py (OpenAI-compatible, Anthropic, and the
offline non-VLM proposer), schema.py (the reply's schema and strict validation), report.py, and the
editable prompt templates in prompts/. CLI: ``dexmpc adapt``.
"""
