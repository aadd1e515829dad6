"""decode_plan and parse_yes_no: the exact actions read from what MLLMs really emit, and fuzzing."""

from __future__ import annotations

import json

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from memctrl.backbones.decoding import _decode, decode_plan, parse_yes_no

NAMES = [
    "turn left",
    "turn right",
    "navigate to the red ball",
    "pick up the red ball",
    "pick up the blue key",
    "pick up the red box",
    "open the grey door",
    "open the cabinet 4",
    "pick up the hammer",
]


def response(plan: list[dict], **extra) -> dict:
    return {
        "visual_state_description": "A red ball is ahead.",
        "reasoning_and_reflection": "The ball is visible.",
        "language_plan": "1. navigate 2. pick up",
        "executable_plan": plan,
        **extra,
    }


PLAN = [
    {"action_id": 2, "action_name": "navigate to the red ball"},
    {"action_id": 3, "action_name": "pick up the red ball"},
]
EXPECTED = ["navigate to the red ball", "pick up the red ball"]


@pytest.mark.parametrize(
    "text",
    [
        pytest.param(json.dumps(response(PLAN)), id="strict-json"),
        pytest.param(str(response(PLAN)), id="python-dict-single-quotes"),
        pytest.param("```json\n" + json.dumps(response(PLAN), indent=2) + "\n```", id="code-fence"),
        pytest.param(
            "Sure! Here is the plan:\n" + json.dumps(response(PLAN)) + "\nLet me know.", id="text-around"
        ),
        pytest.param(json.dumps(response(PLAN)).replace("}, {", "} {"), id="missing-comma-between-entries"),
        pytest.param(
            json.dumps(response(PLAN)).replace(', "action_name"', ' "action_name"'),
            id="missing-comma-in-entry",
        ),
        pytest.param(
            json.dumps(response(PLAN)).replace("action_name", "action_description"), id="action_description"
        ),
        pytest.param(
            json.dumps(response(PLAN)).replace('"action_id": 2', '"action_id": 7'),
            id="id-disagrees-name-wins",
        ),
        pytest.param(
            json.dumps(response(PLAN)).replace("]", ",]").replace("}}", "},}"), id="trailing-commas"
        ),
        pytest.param(
            "{'visual_state_description': 'the robot's view shows a ball', 'executable_plan': "
            "[{'action_id': 2, 'action_name': 'navigate to the red ball'}, {'action_id': 3, 'action_name': "
            "'pick up the red ball'}]}",
            id="apostrophe-inside-single-quoted",
        ),
        pytest.param(
            '{"reasoning": "the "red" ball is ahead", "executable_plan": [{"action_id": 2, "action_name": '
            '"navigate to the red ball"}, {"action_id": 3, "action_name": "pick up the red ball"}]}',
            id="unescaped-inner-quotes",
        ),
        pytest.param(
            '{"executable_plan": [{"action_id": 2, "action_name": "Navigate to the  Red Ball."}, '
            '{"action_id": 3, "action_name": "action id 3: pick up the red ball"}]}',
            id="case-space-punctuation-echoed-id",
        ),
        pytest.param(
            '{"executable_plan": [{"action_id": 2, "action_name": "navigate to the red bal"}, '
            '{"action_id": 3, "action_name": "pick up the red balls"}]}',
            id="near-miss-names",
        ),
        pytest.param(
            'visual_state_description: "The scene ..."\nreasoning_and_reflection: "The user wants ..."\n'
            'executable_plan: {51: "navigate to the red ball", 28: "pick up the red ball"}',
            id="paper-qwen-id-keyed-dict",
        ),
        pytest.param(
            '[{"action_id": 2, "action_name": "navigate to the red ball"}, 3]', id="bare-list-and-id"
        ),
        pytest.param(
            "{“executable_plan”: [“navigate to the red ball”, “pick up the red ball”]}", id="curly-quotes"
        ),
    ],
)
def test_decodes_what_models_emit(text):
    assert decode_plan(text, NAMES) == EXPECTED


def test_paper_example_decodes_by_name_not_id():
    # The paper's Qwen output: the name is valid but sits at another id (28 here would be out of range anyway).
    text = "executable_plan: {51: 'pick up the hammer'}"
    assert decode_plan(text, NAMES) == ["pick up the hammer"]


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ('{"executable_plan": [{"action_id": 0}, {"action_id": 99}]}', ["turn left"]),  # id only when no name
        (
            '{"executable_plan": [{"action_id": 0, "action_name": "fly away"}]}',
            [],
        ),  # a wrong name beats a good id
        (
            '{"executable_plan": [{"action_id": 1}, {"action_name": "dance"}, {"action_id": 0}]}',
            ["turn right"],
        ),
        (
            '{"executable_plan": [{"action_name": "pick up the red key"}]}',
            [],
        ),  # not the blue key nor the red box
        (
            '{"executable_plan": [{"action_name": "open the cabinet 3"}]}',
            [],
        ),  # another instance, not cabinet 4
        ('{"executable_plan": [{"action_id": "6", "action_name": ""}]}', ["open the grey door"]),
        ('{"executable_plan": []}', []),
        ('{"executable_plan": "turn left"}', []),
        ("", []),
        ("I cannot help with that.", []),
        ("[" * 500, []),
    ],
)
def test_invalid_parts_stop_the_plan(text, expected):
    assert decode_plan(text, NAMES) == expected


def test_cut_off_output_keeps_complete_entries_only():
    full = json.dumps(response(PLAN))
    cut = full[: full.index('"pick up the red ball"') + 5]  # cut inside the second entry's name
    assert decode_plan(cut, NAMES) == ["navigate to the red ball"]
    cut = full[: full.index('"action_name": "pick up')]  # second entry has only its id so far
    assert decode_plan(cut, NAMES) == ["navigate to the red ball"]
    # A cut-off bare name is not completed to the closest action ("pick up the red b" is ball or box).
    assert (
        decode_plan('{"executable_plan": ["navigate to the red ball", "pick up the red b', NAMES)
        == EXPECTED[:1]
    )
    assert (
        decode_plan("{'executable_plan': [navigate to the red ball, pick up the red ba", NAMES)
        == EXPECTED[:1]
    )


def test_no_action_names_gives_empty_plan():
    assert decode_plan(json.dumps(response(PLAN)), []) == []


# --- property-based ----------------------------------------------------------------------------------------------

names_strategy = st.lists(
    st.from_regex(r"[a-z]{2,8}( [a-z]{2,8}){0,3}", fullmatch=True), min_size=1, max_size=8, unique=True
)
noise = st.text(max_size=80).filter(lambda s: "executable" not in s.lower())


@settings(max_examples=300, deadline=None)
@given(text=st.text(max_size=400), names=names_strategy)
def test_fuzz_never_raises_and_returns_listed_names(text, names):
    plan = _decode(text, names)  # the uncaught implementation: any exception fails here
    assert all(action in names for action in plan)


@settings(max_examples=200, deadline=None)
@given(
    fragments=st.lists(
        st.sampled_from(
            [
                "{",
                "}",
                "[",
                "]",
                ",",
                ":",
                '"',
                "'",
                "executable_plan",
                "action_name",
                "action_id",
                "12",
                "turn left",
                " ",
                "\n",
                "```json",
                "True",
                "\\",
                "=",
                "“",
            ]
        ),
        max_size=60,
    )
)
def test_fuzz_structured_garbage(fragments):
    assert all(action in NAMES for action in _decode("".join(fragments), NAMES))


@st.composite
def plans(draw):
    names = draw(names_strategy)
    plan = draw(st.lists(st.sampled_from(names), max_size=6))
    # Ids may or may not match: the name always wins.
    ids = draw(st.lists(st.integers(-3, 2 * len(names)), min_size=len(plan), max_size=len(plan)))
    return names, plan, [{"action_id": i, "action_name": n} for i, n in zip(ids, plan, strict=True)]


@settings(max_examples=200, deadline=None)
@given(data=plans(), indent=st.sampled_from([None, 2]))
def test_valid_json_round_trips(data, indent):
    names, plan, entries = data
    assert decode_plan(json.dumps(response(entries), indent=indent), names) == plan


@settings(max_examples=200, deadline=None)
@given(data=plans(), before=noise, after=noise, fence=st.booleans(), python=st.booleans())
def test_wrapped_in_fences_and_noise_still_decodes(data, before, after, fence, python):
    names, plan, entries = data
    body = str(response(entries)) if python else json.dumps(response(entries))
    if fence:
        body = f"```json\n{body}\n```"
    assert decode_plan(f"{before}\n{body}\n{after}", names) == plan


# --- parse_yes_no ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("yes", True),
        ("Yes.", True),
        ("**Yes** - it shows the key.", True),
        ('{"answer": "Yes"}', True),
        ("Keep it.", True),
        ("no", False),
        ("No, nothing useful.", False),
        ('{"keep": false}', False),
        ("I would not keep it.", False),
        ("Don't store this one.", False),
        ("Discard.", False),
        ("", None),
        ("Maybe?", None),
        ("Not sure.", None),
    ],
)
def test_parse_yes_no(text, expected):
    assert parse_yes_no(text) is expected


@settings(max_examples=200, deadline=None)
@given(text=st.text(max_size=200))
def test_parse_yes_no_never_raises(text):
    assert parse_yes_no(text) in (True, False, None)
