"""EmbodiedBench's output schema, and decoding constrained to it (``HFBackbone(json_schema=True)``).

EmbodiedBench serves local models through lmdeploy with ``GenerationConfig(temperature=0,
response_format={"type": "json_schema", ...}, max_new_tokens=2048)`` (``planner/remote_model.py``): every token is
drawn from those that keep the response a prefix of a JSON document valid under :data:`EB_PLAN_SCHEMA`. lmdeploy's
PyTorch engine does this with xgrammar (``lmdeploy/pytorch/engine/guided_process.py``), and so does
:class:`SchemaLogitsProcessor`, as a transformers ``LogitsProcessor`` given to ``generate``: a grammar compiled
once per backbone, one matcher per batch row, and at each step a bitmask of the allowed tokens applied to the logits.

The JSON holds the schema's keys in its order and no others (xgrammar's strict mode) and is written compact
(``any_whitespace=False``: ``", "`` and ``": "`` between items, no other whitespace), so a model cannot spend its
tokens on whitespace; lmdeploy allows any. A response cut off by
``max_new_tokens`` is a valid prefix but not a document, as in EmbodiedBench; ``decoding.decode_plan`` reads
both. xgrammar is an optional dependency: ``pip install 'memctrl[json]'``.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from typing import Any

import torch
from transformers import LogitsProcessor

JSON_EXTRA = "json"  # pyproject.toml's optional dependency group that installs xgrammar

# planner/planner_config/generation_guide.py: `vlm_generation_guide`, verbatim (the descriptions constrain nothing).
EB_PLAN_SCHEMA: dict[str, Any] = {
    "type": "object",
    "properties": {
        "visual_state_description": {
            "type": "string",
            "description": "Description of current state from the visual image",
        },
        "reasoning_and_reflection": {
            "type": "string",
            "description": "summarize the history of interactions and any available environmental feedback. "
            "Additionally, provide reasoning as to why the last action or plan failed and did not finish the task",
        },
        "language_plan": {
            "type": "string",
            "description": "The list of actions to achieve the user instruction. Each action is started by the "
            "step number and the action name",
        },
        "executable_plan": {
            "type": "array",
            "description": "A list of actions needed to achieve the user instruction, with each action having an "
            "action ID and a name. Do not output empty list.",
            "items": {
                "type": "object",
                "properties": {
                    "action_id": {
                        "type": "integer",
                        "description": "The action ID to select from the available actions given by the prompt",
                    },
                    "action_name": {"type": "string", "description": "The name of the action"},
                },
                "required": ["action_id", "action_name"],
            },
        },
    },
    "required": ["visual_state_description", "reasoning_and_reflection", "language_plan", "executable_plan"],
}


def import_xgrammar():
    """xgrammar, or an ImportError that names the extra to install."""
    try:
        import xgrammar
    except ImportError as err:
        raise ImportError(
            f"backbone.json_schema=true constrains responses with xgrammar, which is not installed: "
            f"pip install 'memctrl[{JSON_EXTRA}]' (or set backbone.json_schema=false)"
        ) from err
    return xgrammar


class SchemaConstraint:
    """:data:`EB_PLAN_SCHEMA` compiled for one tokenizer; :meth:`processor` makes a fresh processor per batch.

    Args:
        tokenizer: the model's Hugging Face tokenizer.
        vocab_size: the width of the model's logits (the text config's ``vocab_size``, which may exceed
            ``len(tokenizer)``).
        stop_token_ids: the ids that end a response; only they are allowed once the JSON is complete.
    """

    def __init__(self, tokenizer, vocab_size: int, stop_token_ids: Sequence[int]) -> None:
        xgr = import_xgrammar()
        info = xgr.TokenizerInfo.from_huggingface(
            tokenizer, vocab_size=max(vocab_size, len(tokenizer)), stop_token_ids=list(stop_token_ids)
        )
        self.grammar = xgr.GrammarCompiler(info).compile_json_schema(
            json.dumps(EB_PLAN_SCHEMA), any_whitespace=False
        )

    def processor(self) -> SchemaLogitsProcessor:
        return SchemaLogitsProcessor(self.grammar)


class SchemaLogitsProcessor(LogitsProcessor):
    """Masks every token that would leave a row's response outside the schema (logits set to ``-inf``).

    One instance serves one batch's response, across the ``generate`` calls it is split into (``HFBackbone``'s
    prefill call makes token 1, a second call the rest): each call reads the tokens that ``input_ids`` gained since
    the last one and feeds them to the row's matcher. A row whose matcher has accepted a stop token is left alone
    (``generate`` pads it).
    """

    def __init__(self, grammar) -> None:
        self.xgr = import_xgrammar()
        self.grammar = grammar
        self.matchers: list[Any] = []
        self.seen = 0  # tokens of input_ids already fed to the matchers (the prompt's, at the first call)

    def __call__(self, input_ids: torch.LongTensor, scores: torch.FloatTensor) -> torch.FloatTensor:
        xgr = self.xgr
        if not self.matchers:
            self.matchers = [xgr.GrammarMatcher(self.grammar) for _ in range(input_ids.shape[0])]
            self.bitmask = xgr.allocate_token_bitmask(
                len(self.matchers), self.grammar.tokenizer_info.vocab_size
            )
            self.seen = input_ids.shape[1]
        new = input_ids[:, self.seen :].tolist()  # (B, T): 1 token a step, none at the first call
        self.seen = input_ids.shape[1]
        for row, (matcher, tokens) in enumerate(zip(self.matchers, new, strict=True)):
            for token in tokens:
                if not matcher.is_terminated() and not matcher.accept_token(token):
                    raise RuntimeError(f"row {row}: token {token} breaks the JSON schema the mask allowed")
            if matcher.is_terminated():
                self.bitmask[row].fill_(-1)  # all bits set: nothing masked
            else:
                matcher.fill_next_token_bitmask(self.bitmask, row)
        # xgrammar's C++ kernel on the CPU; plain torch ops elsewhere (no Triton kernel to compile on a GPU).
        backend = "cpu" if scores.device.type == "cpu" else "torch_native"
        xgr.apply_token_bitmask_inplace(scores, self.bitmask.to(scores.device), backend=backend)
        return scores
