"""The agent's tokenizer: a word-level vocabulary of BabyAI-EB's language, built with ``tokenizers``, no hub.

Every word the prompts, the descriptions, the instructions and the action names use is one token (lower-cased;
punctuation and digits split off), and so is each of BabyAI-EB's multi-word units (:func:`phrases`): an object
or door name (``"red ball"``), a skill's verb phrase (``"navigate to the"``), the env's two feedback sentences and
``executable_plan``. An action is then two tokens, a verb and an object, and an object name is copied from the
instruction, the view or the memory as one token; prompts are about 40% shorter than word by word, which is what
the 20-minute CPU budget buys (docs/agent.md). A ``WordLevel`` model has no decoder: decoded text comes back
space-joined (``"executable_plan : [ navigate to the red ball ]"``), which ``decode_plan`` reads by action name. The vocabulary is collected from BabyAI-EB's train split
(instructions, descriptions, action names) rendered through ``memctrl.backbones.prompts`` in both styles, plus
every colour × type name and the numbers a description or a step label can hold.

Special tokens: ``<pad>``, ``<unk>``, ``<image>`` (expanded by the processor into one token per image patch), the
role markers ``<|user|>`` / ``<|assistant|>`` and ``<|end|>``, which ends a turn and is the model's EOS.
"""

from __future__ import annotations

from collections.abc import Iterable

from tokenizers import AddedToken, Tokenizer, models, normalizers, pre_tokenizers
from transformers import PreTrainedTokenizerFast

PAD, UNK, IMAGE, USER, ASSISTANT, END = "<pad>", "<unk>", "<image>", "<|user|>", "<|assistant|>", "<|end|>"
SPECIAL_TOKENS = (PAD, UNK, IMAGE, USER, ASSISTANT, END)
COLORS = ("red", "green", "blue", "purple", "yellow", "grey")  # minigrid's COLOR_NAMES
TYPES = ("ball", "box", "key", "door")
MAX_NUMBER = 200  # step labels (< 30), distances (< 20), room coordinates: every number is one token
# One user turn with images and text items, then the assistant's turn; what HFBackbone renders through
# ``apply_chat_template``. Spaces around markers keep words apart (whitespace is not a token).
CHAT_TEMPLATE = (
    "{% for message in messages %}"
    "{{ '<|' + message['role'] + '|> ' }}"
    "{% if message['content'] is string %}{{ message['content'] }}{% else %}"
    "{% for item in message['content'] %}{% if item['type'] == 'image' %}{{ ' <image> ' }}"
    "{% elif item['type'] == 'text' %}{{ item['text'] }}{% endif %}{% endfor %}{% endif %}"
    "{{ ' <|end|>\n' }}{% endfor %}"
    "{% if add_generation_prompt %}{{ '<|assistant|> ' }}{% endif %}"
)


SKILL_PHRASES = (
    "navigate to the",
    "pick up the",
    "put down the object in hand",
    "open the",
    "go through the",
    "turn left",
    "turn right",
)
FEEDBACK_PHRASES = ("Last action executed successfully.", "Last action is invalid.")
HEADINGS = ("east", "south", "west", "north")  # BabyAIEBEnv's _HEADINGS
ROOMS = tuple((i, j) for i in range(2) for j in range(2))  # BabyAI-EB's 2 x 2 room grid
MAX_DISTANCE = 30  # steps; a 2 x 2 grid of 7-cell rooms is never farther


def description_phrases() -> list[str]:
    """The observation description's recurring units (``envs.babyai.env._describe``), one token each: where an
    object is and how far (``"on your left, 3 steps away"``, ``", 3 steps away"`` after another room's name),
    ``"on your left"``, a door's state, the room and heading (``"You are in room (1, 0), facing north."``),
    ``"in room (1, 0)"``, the hands' state and ``"You see"``. The distance then sits in the same token as the
    direction, right after the object's name: the fact a small agent otherwise misses (docs/agent.md)."""
    where = ("ahead", "on your left", "on your right")
    distances = [f"{w}, {d} steps away" for w in where for d in range(MAX_DISTANCE + 1)]
    distances += [f", {d} steps away" for d in range(MAX_DISTANCE + 1)]
    rooms = [f"You are in room {room}, facing {h}." for room in ROOMS for h in HEADINGS]
    rooms += [f"in room {room}" for room in ROOMS]
    states = ["(closed)", "(open)", "(locked)"]
    return [*distances, *where[1:], *rooms, *states, "Your hands are empty.", "You are carrying the", "You see"]


def phrases() -> list[str]:
    """The multi-word units that are one token each, longest first (so the longest match wins)."""
    names = [f"{color} {kind}" for color in COLORS for kind in TYPES]
    units = [*names, *SKILL_PHRASES, *FEEDBACK_PHRASES, *description_phrases(), "executable_plan"]
    return sorted(units, key=len, reverse=True)


def _pipeline() -> Tokenizer:
    tokenizer = Tokenizer(models.WordLevel(vocab={PAD: 0, UNK: 1}, unk_token=UNK))
    tokenizer.normalizer = normalizers.Lowercase()
    tokenizer.pre_tokenizer = pre_tokenizers.Sequence(
        [
            pre_tokenizers.WhitespaceSplit(),
            pre_tokenizers.Punctuation(),
            pre_tokenizers.Digits(individual_digits=False),
        ]
    )
    return tokenizer


def words_of(texts: Iterable[str]) -> set[str]:
    """The words (tokens) the tokenizer's normalizer and pre-tokenizer make of ``texts``."""
    pipeline = _pipeline()
    out: set[str] = set()
    for text in texts:
        normalized = pipeline.normalizer.normalize_str(text)
        out.update(word for word, _ in pipeline.pre_tokenizer.pre_tokenize_str(normalized))
    return out


def build_tokenizer(texts: Iterable[str]) -> PreTrainedTokenizerFast:
    """A word-level tokenizer over every word in ``texts`` plus BabyAI-EB's names and numbers.

    Examples:
        >>> tokenizer = build_tokenizer(["navigate to the red ball"])
        >>> tokenizer.decode(tokenizer("navigate to the red ball")["input_ids"])
        'navigate to the red ball'
    """
    names = [f"{color} {kind}" for color in COLORS for kind in TYPES]
    numbers = [str(n) for n in range(MAX_NUMBER + 1)]
    words = sorted(words_of([*texts, *names, *numbers]) - set(SPECIAL_TOKENS))
    tokenizer = _pipeline()
    vocab = {PAD: 0, UNK: 1} | {word: i + 2 for i, word in enumerate(words)}
    tokenizer.model = models.WordLevel(vocab=vocab, unk_token=UNK)
    # Added tokens are matched before pre-tokenization, so punctuation and spaces do not split them; phrases are
    # matched after lower-casing, as whole words.
    tokenizer.add_special_tokens(
        [AddedToken(token, special=True, normalized=False) for token in SPECIAL_TOKENS]
    )
    tokenizer.add_tokens(
        [AddedToken(phrase.lower(), single_word=True, normalized=True) for phrase in phrases()]
    )
    return PreTrainedTokenizerFast(
        tokenizer_object=tokenizer,
        pad_token=PAD,
        unk_token=UNK,
        eos_token=END,
        extra_special_tokens={"image_token": IMAGE},
        chat_template=CHAT_TEMPLATE,
    )
