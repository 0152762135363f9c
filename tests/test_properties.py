"""Property-based tests (hypothesis) of what reads untrusted bytes: the teleop page's HTTP
request framing, its message protocol, and a run folder's config.json. Thousands of generated
inputs each; every one is either accepted or refused with the reader's own error, never a
traceback. Each suite runs in seconds on 2 cores (the parsers are called directly, no sockets)."""

import datetime
import json
import math

import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from arbjax.errors import UsageError
from arbjax.run import folder as runs
from arbjax.run.program import PRESETS, TrainConfig
from arbjax.teleop import framing, protocol

# Every health check on; an input that takes a second (a hundred times the slowest seen) fails
# as a slow parse would, yet a busy 2-core machine's pauses do not.
DEADLINE = datetime.timedelta(seconds=1)
EXAMPLES = settings(max_examples=2000, deadline=DEADLINE, database=None)
MAX_BODY = protocol.MAX_BODY_BYTES


def _reader(data: bytes, cuts: list[int]):
    """`recv` handing out `data` in chunks cut at `cuts`, then b"" (the client closed)."""
    points = sorted({c % (len(data) + 1) for c in cuts} | {0, len(data)})
    chunks = [data[a:b] for a, b in zip(points, points[1:]) if b > a]
    return lambda: chunks.pop(0) if chunks else b""


def _read(data: bytes, cuts: list[int]):
    """The request, or the refusal, `read_request` makes of `data`; any other exception fails."""
    try:
        return framing.read_request(_reader(data, cuts), MAX_BODY)
    except framing.BadRequest as err:
        assert err.status in (400, 413, 431) and err.reason and "\n" not in err.reason
        return err
    except framing.ClientGone as err:
        return err


@EXAMPLES
@given(st.binary(max_size=400), st.lists(st.integers(0, 400), max_size=6))
def test_any_bytes_are_a_request_or_a_refusal(data, cuts):
    out = _read(data, cuts)
    if isinstance(out, framing.Request):
        assert len(out.body) <= MAX_BODY and all(k == k.lower() for k in out.headers)


NAMES = st.sampled_from(["Host", "Content-Length", "content-length", "Transfer-Encoding", "Content-Type",
                         "Origin", "X-Arbjax-Session", "Connection", "Expect"])
VALUES = st.one_of(st.integers(0, 2 * MAX_BODY).map(str), st.sampled_from(
    ["chunked", "gzip, chunked", "5, 5", " 7", "+3", "-1", "0x10", "\u00b2", "", "application/json",
     "127.0.0.1:8000", "close", "100-continue"]), st.text(max_size=12))


@st.composite
def requests(draw):
    """A request built from fields that smuggling attempts use, and what it must be read as."""
    method = draw(st.sampled_from(["GET", "POST", "OPTIONS", "PUT", "G\x00T"]))
    fields = [("Host", "127.0.0.1:8000")] + draw(st.lists(st.tuples(NAMES, VALUES), max_size=5))
    # A field's value may go on over a line that starts with a space or tab (obs-fold).
    folds = draw(st.lists(st.sampled_from(["", "", "", " x", "\t", "  17"]), min_size=len(fields),
                          max_size=len(fields)))
    fields = [(k, v + ("\r\n" + f if f else "")) for (k, v), f in zip(fields, folds)]
    body = draw(st.binary(max_size=MAX_BODY + 64))
    head = f"{method} /api HTTP/1.1\r\n" + "".join(f"{k}: {v}\r\n" for k, v in fields) + "\r\n"
    try:
        raw = head.encode("latin-1")
    except UnicodeEncodeError:
        raw = head.encode("utf-8")
    return raw + body, fields, body


@EXAMPLES
@given(requests(), st.lists(st.integers(0, 2000), max_size=6))
@example((b"GET /api HTTP/1.1\r\nHost: 127.0.0.1:8000\r\nContent-Type: \n\r\nHost: 0\r\n\r\n",
          [("Host", "127.0.0.1:8000"), ("Content-Type", "\n"), ("Host", "0")], b""), [])
@example((b"POST /api HTTP/1.1\r\nHost: 127.0.0.1:8000\r\nContent-Length:\r\n 3\r\n\r\nabc",
          [("Host", "127.0.0.1:8000"), ("Content-Length", "\r\n 3")], b"abc"), [])
def test_framing_follows_rfc_9112_section_6(built, cuts):
    """A repeated Content-Length or any Transfer-Encoding is a 400, and so is a head line not
    ended by CRLF or a field folded over two lines (obs-fold); one Content-Length frames exactly
    that many bytes of body, and no byte beyond."""
    data, fields, body = built
    out = _read(data, cuts)
    if any("\r" in v or "\n" in v for _, v in fields):  # a bare CR or LF, or a folded field, inside the head
        assert isinstance(out, framing.BadRequest) and out.status == 400
        return
    names = [k.lower() for k, _ in fields]
    lengths = [v for k, v in fields if k.lower() == "content-length"]
    if isinstance(out, framing.Request):
        assert "transfer-encoding" not in names and len(lengths) <= 1 and names.count("host") == 1
        n = int(lengths[0]) if lengths else 0
        assert n <= MAX_BODY and out.body == body[:n]
    elif isinstance(out, framing.BadRequest) and (names.count("content-length") > 1 or "transfer-encoding" in names):
        assert out.status == 400
    if "transfer-encoding" in names or len(lengths) > 1:
        assert not isinstance(out, framing.Request)


@pytest.mark.parametrize("fields", [1, 40], ids=["one-field", "many-fields"])
@pytest.mark.parametrize("cuts", [[], [9000]], ids=["one-chunk", "two-chunks"])
def test_a_head_over_the_limit_is_a_431_however_it_arrives(fields, cuts):
    """`MAX_HEAD_BYTES` bounds the request line and fields whether the head comes in one chunk
    (where h11's own bound, which holds only while a head is incomplete, does not see it) or in
    several; a head at the limit is read."""
    def head(size):
        start, end = b"GET /state HTTP/1.1\r\nHost: 127.0.0.1:8000\r\n", b"\r\n"
        room = size - len(start) - len(end) - fields * len(b"X-0: \r\n")
        values = [b"a" * (room // fields + (i < room % fields)) for i in range(fields)]
        return start + b"".join(b"X-%d: %s\r\n" % (i % 10, v) for i, v in enumerate(values)) + end

    assert len(head(framing.MAX_HEAD_BYTES)) == framing.MAX_HEAD_BYTES
    assert isinstance(_read(head(framing.MAX_HEAD_BYTES), cuts), framing.Request)
    out = _read(head(framing.MAX_HEAD_BYTES + 1), cuts)
    assert isinstance(out, framing.BadRequest) and out.status == 431, out


JSON_LEAVES = st.one_of(st.none(), st.booleans(), st.integers(-10**20, 10**20), st.floats(allow_nan=True),
                        st.text(max_size=10))
JSON = st.recursive(JSON_LEAVES, lambda inner: st.one_of(st.lists(inner, max_size=4),
                                                         st.dictionaries(st.text(max_size=8), inner, max_size=4)),
                    max_leaves=12)


@st.composite
def messages(draw):
    """A message body: arbitrary bytes, arbitrary JSON, or a message of the protocol's shape
    with one field replaced."""
    kind = draw(st.integers(0, 2))
    if kind == 0:
        return draw(st.binary(max_size=MAX_BODY + 8))
    if kind == 1:
        return json.dumps(draw(JSON)).encode()
    msg = draw(st.sampled_from([{"type": "input", "action": [1, 0]}, {"type": "goal", "goal": 1},
                                {"type": "method", "method": "direct"}, {"type": "claim"}, {"type": "abort"}]))
    key = draw(st.sampled_from(sorted(msg) + ["extra"]))
    return json.dumps({**msg, key: draw(JSON)}).encode()


@EXAMPLES
@given(messages())
def test_any_message_parses_or_is_refused_with_a_reason(body):
    try:
        msg = protocol.parse_message(body, 3, ("direct", "blend"))
    except protocol.MessageError as err:
        assert str(err) and "\n" not in str(err)
        return
    assert msg["type"] in protocol.MESSAGE_TYPES
    json.dumps(msg, allow_nan=False)  # what the session keeps is plain, finite JSON


VALID = runs.config_to_json(PRESETS["cpu"])
KEYS = sorted(k for k in VALID if k not in ("version", "ddpg")) + [f"ddpg.{k}" for k in sorted(VALID["ddpg"])]


@EXAMPLES
@given(st.lists(st.tuples(st.sampled_from(KEYS), JSON), min_size=1, max_size=3))
def test_a_config_json_reads_as_a_valid_config_or_one_line_naming_the_file(changes):
    data = json.loads(json.dumps(VALID))
    for key, value in changes:
        if key.startswith("ddpg."):
            data["ddpg"][key[5:]] = value
        else:
            data[key] = value
    try:
        config = runs.config_from_json(data, "R/config.json")
    except UsageError as err:
        text = str(err)
        assert text.startswith("R/config.json: ") and "\n" not in text
        if len(changes) == 1 and "=" in text:  # a type or range error names the key that changed, or one it is checked against
            assert any(k.split(".")[-1] in text for k in KEYS)
        return
    assert isinstance(config, TrainConfig) and config.validate() is config
    for value in (config.intent_beta, config.peak_threshold, config.ddpg.actor_lr, config.ddpg.gamma):
        assert math.isfinite(value)


@pytest.mark.parametrize("key, value, words", [
    ("seeds", "twelve", 'seeds="twelve": must be an integer'),
    ("eval_episodes", "x", 'eval_episodes="x": must be an integer'),
    ("ddpg.actor_lr", "NaN", 'ddpg.actor_lr="NaN": must be a finite number'),
    ("ddpg.actor_lr", math.nan, "ddpg.actor_lr=NaN: must be a finite number"),
    ("subpolicy", 5, "subpolicy=5: must be a string or null"),
    ("variants", "combined", 'variants="combined": must be a list of strings'),
    ("seeds", 0, "seeds=0: must be an integer in [1, 2147483647]"),
    ("seeds", 10**24, "seeds=1000000000000000000000000: must be an integer in [1, 2147483647]"),
    ("seed", 2**64, "seed=18446744073709551616: must be an integer in [-2**63, 2**63) (a PRNG seed is an int64)"),
])
def test_the_config_reader_names_the_file_key_and_value(key, value, words):
    data = json.loads(json.dumps(VALID))
    if key.startswith("ddpg."):
        data["ddpg"][key[5:]] = value
    else:
        data[key] = value
    with pytest.raises(UsageError) as err:
        runs.config_from_json(data, "R/config.json")
    assert str(err.value) == f"R/config.json: {words}" or str(err.value).startswith(f"R/config.json: {words}")
