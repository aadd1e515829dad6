"""Decoding an MLLM's plan by action *name* (the paper's decoder modification), robust to what models emit.

EmbodiedBench's ``json_to_action`` runs ``json.loads`` and reads ``action_id``: any stray quote, fence or sentence
around the JSON is an error, and a plan whose ids do not match its names (the paper's Qwen example, ``{51: "pick
up the hammer"}`` where that action's id is 28) executes the wrong actions. The paper decodes by name instead.
:func:`decode_plan` reads the ``executable_plan`` value with a lenient parser (single-quoted Python dicts, unquoted
keys, missing or trailing commas, code fences and text around the JSON, output cut off by ``max_new_tokens``),
maps each entry to an action by its name (exact, then case/space-insensitive, then the closest name with
``difflib`` ratio >= :data:`NAME_SIMILARITY_CUTOFF`), and uses an entry's id only when it carries no name.
Like EmbodiedBench, the plan stops at the first entry that names no valid action.
"""

from __future__ import annotations

import difflib
import functools
import re
from collections.abc import Sequence
from typing import Any

# The closest action name counts as meant when its difflib ratio to the emitted name is at least this.
NAME_SIMILARITY_CUTOFF = 0.85

# Where the plan's value starts: the key, an optional closing quote, then ':' or '='.
_PLAN_KEY = re.compile(r"executable[ _-]?plan\W{0,3}?\s*[:=]", re.IGNORECASE)
# Keys that carry an entry's action name, most specific first; and its id.
_NAME_KEYS = ("action_name", "action_description", "name", "action", "description", "skill")
_ID_KEYS = ("action_id", "id", "action_index", "index")
_QUOTES = {'"': '"', "'": "'", "“": "”", "‘": "’", "”": "”", "’": "’"}
_CLOSERS = set(",:}]")
_NUMBER = re.compile(r"[-+]?\d+(?:\.\d+)?(?:[eE][-+]?\d+)?(?![\w.])")
_BAREWORD_STOP = set(",:=}]\n[{") | set(_QUOTES)
_ANSWER_WORDS = (frozenset({"yes", "y", "yeah", "yep", "true"}), frozenset({"no", "n", "nope", "false"}))
_VERB_WORDS = (
    frozenset({"keep", "store", "save", "remember"}),
    frozenset({"discard", "skip", "drop", "forget"}),
)
_NEGATIONS = frozenset({"not", "don't", "dont", "never", "shouldn't", "wouldn't"})
_STOPWORDS = frozenset({"a", "an", "the", "to", "at", "of", "on", "in", "into", "object"})
_BRACKET = re.compile(r"[\[{]")
_CUT_OFF = object()  # key marking a dict that the text ended inside of
_ECHOED_ID = re.compile(
    r"^(?:action\s*id\s*\d+\s*[:,.-]?|step\s*\d+\s*[:.)-]|\d+\s*[:.)-])\s*", re.IGNORECASE
)


def decode_plan(text: str, action_names: Sequence[str]) -> list[str]:
    """The executable plan in an MLLM's response, as action names from ``action_names``.

    Args:
        text: the raw response (EmbodiedBench's JSON, more or less).
        action_names: this episode's action names; position ``i`` is action id ``i``.

    Returns:
        The plan's actions, in order, up to the first entry that names no valid action; ``[]`` when nothing
        valid can be read. Never raises.

    Examples:
        >>> names = ["turn left", "navigate to the red ball", "pick up the red ball"]
        >>> decode_plan('```json\\n{"executable_plan": [{"action_id": 7, "action_name": "pick up the red ball"}]}\\n```', names)
        ['pick up the red ball']
        >>> decode_plan("executable_plan: {51: 'navigate to the red bal', 0: 'turn left'}", names)
        ['navigate to the red ball', 'turn left']
    """
    try:
        return _decode(str(text), list(action_names))
    except Exception:  # a parser bug must not stop an episode: an unreadable plan is an invalid action
        return []


def _decode(text: str, action_names: list[str]) -> list[str]:
    try:
        entries = _plan_entries(text)
    except _TooDeep:
        return []
    return _resolve(entries, action_names)


def parse_yes_no(text: str) -> bool | None:
    """A yes/no answer (the μ_Simple gate): ``True``, ``False``, or ``None`` when it says neither.

    The first answer word decides (yes/true or no/false); failing that, the first verb (keep/store or
    discard/skip). A "not", "don't" or "never" just before yes/keep negates it. JSON such as ``{"keep": false}``
    and markdown such as ``**No.**`` work.

    Examples:
        >>> parse_yes_no("**Yes.** It shows the key."), parse_yes_no("I would not keep it"), parse_yes_no("?")
        (True, False, None)
    """
    words = re.findall(r"[a-z]+(?:'[a-z]+)?", str(text).lower())
    for positive, negative in (_ANSWER_WORDS, _VERB_WORDS):
        for i, word in enumerate(words):
            if word in positive:
                return not any(w in _NEGATIONS for w in words[max(0, i - 2) : i])
            if word in negative:
                return False
    return None


def _plan_entries(text: str) -> list[Any]:
    """The raw entries of the plan: dicts, strings, ids or ``(key, value)`` pairs, in order."""
    text = text.replace("```json", " ").replace("```", " ")
    for match in _PLAN_KEY.finditer(text):
        value, _ = _Lenient(text, match.end()).value()
        if isinstance(value, (list, dict)):
            return _entries_of(value)
    # No usable "executable_plan": the first list of actions (or single action dict) in any value of the text.
    pos = 0
    while (start := _next_bracket(text, pos)) is not None:
        value, end = _Lenient(text, start).value()
        if (found := _find_actions(value)) is not None:
            return _entries_of(found)
        pos = max(end, start + 1)
    return []


def _next_bracket(text: str, pos: int) -> int | None:
    match = _BRACKET.search(text, pos)
    return match.start() if match else None


def _find_actions(value: Any) -> list | dict | None:
    """The first list holding an action dict or name, or the first action dict, depth first."""
    if isinstance(value, dict):
        if _is_action_dict(value):
            return value
        children = list(value.values())
    elif isinstance(value, list):
        if any(isinstance(item, str) or (isinstance(item, dict) and _is_action_dict(item)) for item in value):
            return value
        children = value
    else:
        return None
    for child in children:
        if (found := _find_actions(child)) is not None:
            return found
    return None


def _entries_of(value: list | dict) -> list[Any]:
    if isinstance(value, list):
        return value
    if _is_action_dict(value):
        return [value]
    # {51: "pick up the hammer", ...} (the paper's Qwen output) or {"step 1": {...}}: keys may be ids.
    return [(key, item) for key, item in value.items()]


def _is_action_dict(value: dict) -> bool:
    return any(str(key).lower() in _NAME_KEYS + _ID_KEYS for key in value)


def _resolve(entries: list[Any], action_names: list[str]) -> list[str]:
    if not action_names:
        return []
    lookup = _lookup(tuple(action_names))
    plan = []
    for entry in entries:
        name, action_id = _name_and_id(entry)
        if name is not None:
            action = _match_name(name, lookup)
        elif action_id is not None and 0 <= action_id < len(action_names):
            action = action_names[action_id]
        else:
            action = None
        if action is None:
            break
        plan.append(action)
    return plan


@functools.lru_cache(maxsize=256)
def _lookup(action_names: tuple[str, ...]) -> dict[str, str]:
    # Normalised name -> name; the first of duplicates wins. Cached: an episode decodes against one list.
    return {_normalize(name): name for name in reversed(action_names)}


def _name_and_id(entry: Any) -> tuple[str | None, int | None]:
    """An entry's action name (``None`` if it has none) and id (``None`` if none or not an int)."""
    if isinstance(entry, tuple):  # (key, value) from an id-keyed dict
        key, value = entry
        name, action_id = _name_and_id(value)
        return name, action_id if action_id is not None else _as_id(key)
    if isinstance(entry, dict):
        if _CUT_OFF in entry:  # the entry may have been about to name another action
            return None, None
        lowered = {str(key).lower(): item for key, item in entry.items()}
        name = next(
            (lowered[k] for k in _NAME_KEYS if isinstance(lowered.get(k), str) and lowered[k].strip()), None
        )
        action_id = next((_as_id(lowered[k]) for k in _ID_KEYS if _as_id(lowered.get(k)) is not None), None)
        return name, action_id
    if isinstance(entry, list) and len(entry) == 2:  # [id, name]
        return _name_and_id((entry[0], entry[1]))
    if isinstance(entry, _Truncated):
        return None, None
    if isinstance(entry, str) and entry.strip() and _as_id(entry) is None:
        return entry, None
    return None, _as_id(entry)


def _as_id(value: Any) -> int | None:
    if isinstance(value, bool):
        return None
    if isinstance(value, int):
        return value
    if isinstance(value, float) and value.is_integer():
        return int(value)
    if isinstance(value, str) and value.strip().isdigit():
        return int(value.strip())
    return None


def _normalize(name: str) -> str:
    name = " ".join(name.lower().replace("_", " ").split())
    return name.strip(" .,;:!?\"'`*")


def _match_name(name: str, lookup: dict[str, str]) -> str | None:
    key = _normalize(name)
    if key in lookup:
        return lookup[key]
    key = _normalize(_ECHOED_ID.sub("", key))  # "action id 3: turn left", "2. turn left"
    if key in lookup:
        return lookup[key]
    for close in difflib.get_close_matches(key, list(lookup), n=3, cutoff=NAME_SIMILARITY_CUTOFF):
        if _covers(key, close):
            return lookup[close]
    return None


def _covers(emitted: str, candidate: str) -> bool:
    """Whether every content word of ``candidate`` shows up in ``emitted``, as a substring or a near-miss word.

    A high character ratio alone would take "pick up the red key" for "pick up the blue key" or "open the cabinet
    3" for "open the cabinet 4": different objects, which must stay an invalid action, not become another one.
    """
    squashed = emitted.replace(" ", "")
    words = emitted.split()
    for word in candidate.split():
        if word in _STOPWORDS or word in squashed:
            continue
        if word.isdigit() or not any(difflib.SequenceMatcher(None, word, w).ratio() >= 0.75 for w in words):
            return False
    return True


class _TooDeep(Exception):
    pass


class _Truncated(str):
    """A string the text ended inside of: a name cut off by ``max_new_tokens`` may have been another action's."""


class _Lenient:
    """A forgiving reader of JSON / Python-literal values that returns what it has on malformed or cut-off text.

    Accepts single, double and curly quotes, unquoted keys and bare words, ``True/False/None``, missing and trailing
    commas, ``=`` for ``:``. A quote closes a string only when what follows it can follow a value (a comma, colon,
    bracket, newline, another quote or the end), so apostrophes and unescaped inner quotes stay inside the string.
    """

    def __init__(self, text: str, pos: int) -> None:
        self.text, self.pos, self.depth = text, pos, 0

    def value(self) -> tuple[Any, int]:
        self._skip_space()
        if self.pos >= len(self.text):
            return None, self.pos
        char = self.text[self.pos]
        if char in "{[":
            self.depth += 1
            if self.depth > 50:  # deeply nested garbage: stop instead of recursing on
                raise _TooDeep
            out = self._object() if char == "{" else self._array()
            self.depth -= 1
            return out, self.pos
        if char in _QUOTES:
            return self._string(), self.pos
        return self._scalar(), self.pos

    def _skip_space(self) -> None:
        while self.pos < len(self.text) and self.text[self.pos].isspace():
            self.pos += 1

    def _object(self) -> dict:
        out: dict = {}
        self.pos += 1
        while True:
            self._skip_separators()
            if self.pos >= len(self.text):
                out[_CUT_OFF] = True
                return out
            if self.text[self.pos] in "}]":
                self.pos += 1
                return out
            start = self.pos
            key, _ = self.value()
            self._skip_space()
            if self.pos < len(self.text) and self.text[self.pos] in ":=":
                self.pos += 1
                item, _ = self.value()
            else:
                item = None
            if isinstance(key, (dict, list)):
                key = str(key)
            out[key] = item
            if self.pos == start:  # no progress on a stray character: skip it
                self.pos += 1

    def _array(self) -> list:
        out: list = []
        self.pos += 1
        while True:
            self._skip_separators()
            if self.pos >= len(self.text) or self.text[self.pos] in "]}":
                self.pos += 1
                return out
            start = self.pos
            item, _ = self.value()
            out.append(item)
            if self.pos == start:
                self.pos += 1

    def _skip_separators(self) -> None:
        while self.pos < len(self.text) and (self.text[self.pos].isspace() or self.text[self.pos] in ",;"):
            self.pos += 1

    def _string(self) -> str:
        close = _QUOTES[self.text[self.pos]]
        self.pos += 1
        chars = []
        while self.pos < len(self.text):
            char = self.text[self.pos]
            if char == "\\" and self.pos + 1 < len(self.text):
                nxt = self.text[self.pos + 1]
                chars.append({"n": "\n", "t": "\t", "r": "\r"}.get(nxt, nxt))
                self.pos += 2
                continue
            if (char == close or (char in '"”' and close in '"”')) and self._ends_value(self.pos + 1):
                self.pos += 1
                return "".join(chars)
            chars.append(char)
            self.pos += 1
        return _Truncated("".join(chars))

    def _ends_value(self, pos: int) -> bool:
        while pos < len(self.text) and self.text[pos] in " \t":
            pos += 1
        return (
            pos >= len(self.text)
            or self.text[pos] in _CLOSERS
            or self.text[pos] in "\r\n"
            or self.text[pos] in _QUOTES
        )

    def _scalar(self) -> Any:
        # A number or literal ends at the first non-word character (`2 "action_name"` is 2 then a key).
        if match := _NUMBER.match(self.text, self.pos):
            self.pos = match.end()
            number = match.group()
            return float(number) if any(c in number for c in ".eE") else int(number)
        start = self.pos
        while self.pos < len(self.text) and self.text[self.pos] not in _BAREWORD_STOP:
            self.pos += 1
        word = self.text[start : self.pos].strip()
        if self.pos >= len(self.text):
            return _Truncated(word)
        return {"true": True, "false": False, "null": None, "none": None}.get(word.lower(), word)
