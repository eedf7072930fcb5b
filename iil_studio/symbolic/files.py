"""Reward files: one reward, its input names and free metadata, as versioned JSON.

A flat tree::

    {
      "format": "iil-studio/reward",
      "schema_version": 1,
      "kind": "tree",
      "inputs": ["torso_height", "torso_angle"],
      "tree": "add s0 mul 0.5 s1",
      "infix": "torso_height + 0.5 * torso_angle",
      "metadata": {"version": 3, "author": "ana", "created_at": "2025-01-01T12:00:00+00:00"}
    }

A hierarchical reward has ``"kind": "hierarchical"`` and, instead of ``"tree"``,
``"hi"`` (a prefix string), ``"lo"`` (a list of prefix strings, ``x_k`` is ``lo[k - 1]``)
and ``"limits"`` (``{"hi_max_length": 40, "lo_max_length": 15}``); its ``"infix"`` is an
object ``{"hi": ..., "lo": [...]}``.

Trees are stored in prefix form (:meth:`~iil_studio.symbolic.tree.Tree.prefix`): it names
inputs by index and does not depend on the infix printer or parser, so a file stays
readable when those change. ``"infix"`` is written for people and ignored on load.

Loading is strict — a foreign, damaged or newer file raises a
:class:`~iil_studio.symbolic.errors.RewardError` that names the file and the problem,
rather than yielding a reward that silently differs from the one saved. Saving validates
everything first and then replaces the file atomically, so an existing file is never left
half-written.
"""

from __future__ import annotations

import io
import json
import os
import secrets
import zipfile
import zlib
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from iil_studio.symbolic.errors import RewardError
from iil_studio.symbolic.text import to_infix
from iil_studio.symbolic.tree import HierarchicalReward, InputSpace, Reward, Tree, TreeRules, Var

#: The value of the ``"format"`` field of every reward file.
FORMAT_TAG = "iil-studio/reward"
#: The newest schema this version writes and reads.
SCHEMA_VERSION = 1
#: Files larger than this are refused unread: a reward file is a few kilobytes, and a big
#: file picked by mistake (a data set, a video) should fail fast rather than fill memory.
MAX_FILE_BYTES = 8 * 1024 * 1024

#: How messages call the tree of a flat reward.
FLAT_LABEL = "tree"

_COMMON_FIELDS = ("format", "schema_version", "kind", "inputs", "infix", "metadata")
_KIND_FIELDS = {"tree": ("tree",), "hierarchical": ("hi", "lo", "limits")}


@dataclass(frozen=True)
class RewardFile:
    """The content of a reward file.

    :param reward: the reward (a hierarchical one carries ``n_inputs = inputs.size``, so
        edits keep rejecting inputs out of range).
    :param inputs: the input names the reward was saved with.
    :param metadata: the free JSON object stored beside the reward (version, author, ...).
    """

    reward: Reward
    inputs: InputSpace
    metadata: dict[str, Any] = field(default_factory=dict)

    def reading(self, inputs: InputSpace, source: str, where: str) -> tuple[Reward, str | None]:
        """The reward reading the columns of ``inputs`` (another data set's, e.g.) by the
        names it was saved with, wherever those stand there.

        A reward saved on one task's data and used on data whose columns are ordered
        differently, or hold more inputs, would otherwise read the wrong columns in silence.
        Where either side has only the default names ``s0 …`` there is nothing to match and
        the columns are read by position.

        :param inputs: the input names of the data the reward will read.
        :param source: how messages name that data.
        :param where: how messages name this file.
        :return: the reward, and a warning when only one side has names (else ``None``).
        :raises RewardError: the reward reads a name ``inputs`` lacks.
        """
        unnamed = (self.inputs == InputSpace.default(self.inputs.size), inputs == InputSpace.default(inputs.size))
        if any(unnamed):
            warning = None
            if not all(unnamed):
                warning = (f"{where if unnamed[0] else source} has no input names; "
                           "the reward reads the columns by position")
            return self.reward, warning
        trees = [self.reward.hi, *self.reward.lo] if isinstance(self.reward, HierarchicalReward) else [self.reward]
        used = [self.inputs.name(j) for j in sorted(set().union(*(t.variables() for t in trees)))]
        column = {name: j for j, name in enumerate(inputs.names)}
        missing = [name for name in used if name not in column]
        if missing:
            raise RewardError(f"reward file {where} reads inputs ({', '.join(used)}); {source} has "
                              f"({', '.join(inputs.names)}), without {', '.join(missing)}")

        def moved(tree: Tree) -> Tree:
            return Tree(tuple(Var(column[self.inputs.name(t.index)]) if isinstance(t, Var) else t
                              for t in tree.tokens))

        if isinstance(self.reward, HierarchicalReward):
            r = self.reward
            return HierarchicalReward(moved(r.hi), tuple(moved(lo) for lo in r.lo), r.hi_max_length,
                                      r.lo_max_length, inputs.size), None
        return moved(self.reward), None


# -- encoding ---------------------------------------------------------------------------


def flat_rules(n_inputs: int | None) -> TreeRules:
    """Rules of a flat (non-hierarchical) reward tree: any operator, no LO references.

    :param n_inputs: number of inputs, to reject ``s_j`` out of range (``None``: unchecked).
    """
    return TreeRules(max_length=None, allow_logic=True, max_ref=0, n_inputs=n_inputs, label=FLAT_LABEL)


def check_tree(rules: TreeRules, tree: Tree) -> None:
    """``rules.check(tree)``, with the tree's label added to messages that lack it (an
    input out of range is otherwise reported without saying which LO tree holds it).

    :param rules: the rules of the tree.
    :param tree: the tree to check.
    :raises RewardError: naming the tree, node path and rule broken.
    """
    try:
        rules.check(tree)
    except RewardError as e:
        # A flat reward has one tree: naming it would only add noise.
        if rules.label in e.message or rules.label == FLAT_LABEL:
            raise
        raise RewardError(f"{rules.label}: {e.message}") from None


def validate_reward(reward: Reward, n_inputs: int | None) -> Reward:
    """Check ``reward`` against the rules of its kind and return it (hierarchical rewards
    are rebuilt with ``n_inputs``, so the result enforces the input range from then on).

    :param reward: a :class:`Tree` or :class:`HierarchicalReward`.
    :param n_inputs: number of inputs (``None``: the range is not checked).
    :raises RewardError: naming the tree, node path and rule broken.
    """
    if isinstance(reward, HierarchicalReward):
        check_tree(replace(reward.hi_rules, n_inputs=n_inputs), reward.hi)
        for k, lo in enumerate(reward.lo, start=1):
            check_tree(replace(reward.lo_rules(k), n_inputs=n_inputs), lo)
        return replace(reward, n_inputs=n_inputs)
    if isinstance(reward, Tree):
        check_tree(flat_rules(n_inputs), reward)
        return reward
    raise RewardError(f"a reward is a Tree or a HierarchicalReward, got {type(reward).__name__}")


def encode_reward(reward: Reward) -> dict[str, Any]:
    """The reward-specific fields of a reward file: ``kind`` and the prefix trees (and
    ``limits`` for hierarchical rewards). Used inside files and edit histories.

    :param reward: the reward to encode (not validated here).
    """
    if isinstance(reward, HierarchicalReward):
        return {
            "kind": "hierarchical",
            "hi": reward.hi.prefix(),
            "lo": [lo.prefix() for lo in reward.lo],
            "limits": {"hi_max_length": reward.hi_max_length, "lo_max_length": reward.lo_max_length},
        }
    return {"kind": "tree", "tree": reward.prefix()}


def _infix(reward: Reward, inputs: InputSpace) -> str | dict[str, Any]:
    if isinstance(reward, HierarchicalReward):
        return {"hi": to_infix(reward.hi, inputs), "lo": [to_infix(lo, inputs) for lo in reward.lo]}
    return to_infix(reward, inputs)


def _check_metadata(metadata: Mapping[str, Any] | None) -> dict[str, Any]:
    if metadata is None:
        return {}
    if not isinstance(metadata, Mapping):
        raise RewardError(f"metadata must be a mapping, got {type(metadata).__name__}")
    bad_keys = [k for k in metadata if not isinstance(k, str)]
    if bad_keys:
        raise RewardError(f"metadata keys must be strings, got {bad_keys[0]!r}")
    try:
        # allow_nan=False: NaN/Infinity are not JSON and other tools would reject the file.
        text = json.dumps(metadata, allow_nan=False, ensure_ascii=False)
    except (TypeError, ValueError) as e:
        raise RewardError(f"metadata is not JSON-serialisable: {e}") from None
    try:
        # As save_reward writes it. Only a lone surrogate has no UTF-8 form: os.fsdecode of
        # a non-UTF-8 file name makes one, and a loaded file may hold a "\ud800" escape.
        text.encode("utf-8")
    except UnicodeEncodeError as e:
        raise RewardError(f"metadata holds a lone surrogate {e.object[e.start]!a}, which UTF-8 cannot encode") from None
    return dict(metadata)


def reward_to_dict(reward: Reward, inputs: InputSpace, metadata: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The JSON object of a reward file (see the module docstring for the layout).

    :param reward: the reward; validated against its rules and ``inputs``.
    :param inputs: the input names; every ``s_j`` of the reward must have ``j < inputs.size``.
    :param metadata: a JSON-serialisable mapping with string keys (``None``: empty).
    :raises RewardError: if the reward, inputs or metadata are invalid.
    """
    if not isinstance(inputs, InputSpace):
        raise RewardError(f"inputs must be an InputSpace, got {type(inputs).__name__}")
    reward = validate_reward(reward, inputs.size)
    meta = _check_metadata(metadata)
    body = encode_reward(reward)
    return {
        "format": FORMAT_TAG,
        "schema_version": SCHEMA_VERSION,
        "kind": body.pop("kind"),
        "inputs": list(inputs.names),
        **body,
        "infix": _infix(reward, inputs),
        "metadata": meta,
    }


# -- decoding ---------------------------------------------------------------------------


def _type_name(value: Any) -> str:
    names = {dict: "an object", list: "an array", str: "a string", bool: "a boolean", type(None): "null"}
    if type(value) in names:
        return names[type(value)]
    return "a number" if isinstance(value, (int, float)) else type(value).__name__


def _get(data: Mapping[str, Any], key: str, kind: type, what: str) -> Any:
    if key not in data:
        raise RewardError(f"missing field {key!r} ({what})")
    value = data[key]
    # bool is an int subclass; a `true` where a number belongs is a typo, not a 1.
    if not isinstance(value, kind) or (isinstance(value, bool) and kind is not bool):
        raise RewardError(f"field {key!r} must be {what}, got {_type_name(value)}")
    return value


def _prefix_tree(text: Any, where: str) -> Tree:
    if not isinstance(text, str):
        raise RewardError(f"{where} must be a prefix string such as 'add s0 0.5', got {_type_name(text)}")
    if not text.split():
        raise RewardError(f"{where} is empty")
    try:
        return Tree.from_prefix(text)
    except RewardError as e:
        raise RewardError(f"{where}: {e.message}") from None


def _positive_int(data: Mapping[str, Any], key: str) -> int:
    value = _get(data, key, int, "a positive integer")
    if value < 1:
        raise RewardError(f"field {key!r} must be a positive integer, got {value}")
    return value


def decode_reward(data: Mapping[str, Any], n_inputs: int | None = None) -> Reward:
    """Inverse of :func:`encode_reward`; validates the trees and their rules.

    :param data: an object with ``kind`` and the fields of that kind.
    :param n_inputs: number of inputs, to reject ``s_j`` out of range (``None``: unchecked).
    :raises RewardError: naming the field and the problem.
    """
    kind = _get(data, "kind", str, "'tree' or 'hierarchical'")
    if kind == "tree":
        reward: Reward = _prefix_tree(_get(data, "tree", str, "a prefix string"), "field 'tree'")
    elif kind == "hierarchical":
        hi = _prefix_tree(_get(data, "hi", str, "a prefix string"), "field 'hi'")
        lo_texts = _get(data, "lo", list, "an array of prefix strings")
        lo = tuple(_prefix_tree(t, f"field 'lo' item {i} (x{i + 1})") for i, t in enumerate(lo_texts))
        limits = _get(data, "limits", dict, "an object with 'hi_max_length' and 'lo_max_length'")
        extra = sorted(set(limits) - {"hi_max_length", "lo_max_length"})
        if extra:
            raise RewardError(f"field 'limits' has unknown entry {extra[0]!r}")
        reward = HierarchicalReward(
            hi, lo, _positive_int(limits, "hi_max_length"), _positive_int(limits, "lo_max_length")
        )
    else:
        raise RewardError(f"field 'kind' must be 'tree' or 'hierarchical', got {kind!r}")
    return validate_reward(reward, n_inputs)


def reward_from_dict(data: Any) -> RewardFile:
    """Inverse of :func:`reward_to_dict`: check the format tag, schema version, fields,
    tokens, references and input range.

    :param data: the decoded JSON value of a reward file.
    :raises RewardError: naming the problem (foreign format, newer schema, missing or
        mistyped field, invalid token, reference or input out of range, ...).
    """
    if not isinstance(data, dict):
        raise RewardError(f"not a reward file: the top level is {_type_name(data)}, expected an object")
    if "format" not in data:
        raise RewardError(f"not an iil-studio reward file: it has no 'format' field (expected {FORMAT_TAG!r})")
    if data["format"] != FORMAT_TAG:
        raise RewardError(f"not an iil-studio reward file: format is {data['format']!r}, expected {FORMAT_TAG!r}")
    version = _get(data, "schema_version", int, "an integer")
    if version > SCHEMA_VERSION:
        raise RewardError(
            f"schema_version {version} is newer than this iil-studio supports ({SCHEMA_VERSION}); "
            "update iil-studio to read this file"
        )
    if version < 1:
        raise RewardError(f"schema_version must be at least 1, got {version}")
    kind = _get(data, "kind", str, "'tree' or 'hierarchical'")
    if kind in _KIND_FIELDS:
        # Unknown fields are refused: a misspelt 'metdata' would otherwise vanish on the next save.
        unknown = sorted(set(data) - set(_COMMON_FIELDS) - set(_KIND_FIELDS[kind]))
        if unknown:
            raise RewardError(f"unknown field {unknown[0]!r} in a {kind!r} reward file")
    names = _get(data, "inputs", list, "an array of input names")
    if not all(isinstance(n, str) for n in names):
        bad = next(n for n in names if not isinstance(n, str))
        raise RewardError(f"field 'inputs' must hold strings, got {_type_name(bad)} {bad!r}")
    try:
        inputs = InputSpace(tuple(names))
    except RewardError as e:
        raise RewardError(f"field 'inputs': {e.message}") from None
    metadata = _get(data, "metadata", dict, "an object") if "metadata" in data else {}
    return RewardFile(decode_reward(data, inputs.size), inputs, dict(metadata))


def _reject_duplicates(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in pairs:
        if key in out:
            # json.loads would keep the last silently; two 'tree' fields mean a bad merge.
            raise RewardError(f"duplicate key {key!r}")
        out[key] = value
    return out


def _reject_constant(name: str) -> Any:
    raise RewardError(f"{name} is not valid JSON")


def _parse_int(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        # int() refuses more digits than sys.get_int_max_str_digits() (4300 by default).
        raise RewardError(f"a number of {len(text.lstrip('-'))} digits is too long for a reward file") from None


def _parse_json(raw: bytes) -> Any:
    if not raw.strip():
        raise RewardError("the file is empty" if not raw else "the file holds only whitespace")
    try:
        # utf-8-sig: editors on Windows add a byte-order mark; it is not damage.
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        raise RewardError(f"not UTF-8 text: byte 0x{raw[e.start]:02x} at offset {e.start} cannot be decoded") from None
    try:
        return json.loads(
            text, object_pairs_hook=_reject_duplicates, parse_constant=_reject_constant, parse_int=_parse_int
        )
    except RecursionError:
        raise RewardError("the JSON nests too deeply to be a reward file") from None
    except json.JSONDecodeError as e:
        # Running out of text, inside a string or between tokens, is what a cut-off copy looks like.
        if e.pos >= len(text.rstrip()) or e.msg.startswith("Unterminated string"):
            raise RewardError(
                f"the file ends early (truncated?): {e.msg} at line {e.lineno} column {e.colno}"
            ) from None
        raise RewardError(f"not valid JSON: {e.msg} at line {e.lineno} column {e.colno}") from None


def load_reward(path: str | os.PathLike[str]) -> RewardFile:
    """Read a reward file written by :func:`save_reward`.

    :param path: the file.
    :raises RewardError: ``"reward file PATH: PROBLEM"`` for a missing, unreadable, empty,
        non-UTF-8, truncated, non-JSON, foreign, newer or invalid file.
    """
    where = f"reward file {os.fspath(path)}"
    try:
        with open(path, "rb") as f:
            raw = f.read(MAX_FILE_BYTES + 1)
    except FileNotFoundError:
        raise RewardError(f"{where}: no such file") from None
    except IsADirectoryError:
        raise RewardError(f"{where}: is a folder, not a file") from None
    except OSError as e:
        raise RewardError(f"{where}: cannot be read ({e.strerror or e})") from None
    if len(raw) > MAX_FILE_BYTES:
        raise RewardError(f"{where}: larger than {MAX_FILE_BYTES} bytes; not a reward file")
    try:
        return reward_from_dict(_parse_json(raw))
    except RewardError as e:
        raise RewardError(f"{where}: {e.message}") from None


# -- writing ----------------------------------------------------------------------------


def read_npz(path: str | os.PathLike[str], error: type[Exception], where: str) -> dict[str, np.ndarray]:
    """Every array of the ``.npz`` file at ``path``, read at once with pickles refused.

    A file that is not one — not a zip archive, a damaged member, a truncated archive —
    raises ``error(f"{where}: not a readable .npz file (REASON)")`` rather than the
    exception numpy, zipfile or zlib would raise.

    :param path: the file.
    :param error: the caller's exception class.
    :param where: how the message names the file.
    """
    p = Path(path)
    if p.is_file() and not zipfile.is_zipfile(p):
        # np.load would try the file as a pickle or a .npy and say so, which misleads.
        raise error(f"{where}: not a readable .npz file (not a zip archive)")
    try:
        with np.load(p, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    # A damaged deflate stream raises zlib.error; an encrypted or unsupported member, RuntimeError.
    except (zipfile.BadZipFile, zlib.error, OSError, ValueError, EOFError, KeyError, RuntimeError) as exc:
        raise error(f"{where}: not a readable .npz file ({exc})") from None


def write_npz(path: str | os.PathLike[str], error: type[Exception], **arrays: np.ndarray) -> None:
    """Write ``arrays`` as a compressed ``.npz`` at ``path``, replaced atomically
    (:func:`replace_file`); what :func:`read_npz` reads back."""
    buffer = io.BytesIO()
    np.savez_compressed(buffer, **arrays)
    replace_file(path, buffer.getvalue(), error)


def replace_file(path: str | os.PathLike[str], data: bytes, error: type[Exception]) -> None:
    """:func:`atomic_write`, with a failure raised as ``error`` naming the file.

    :raises error: ``f"{path}: cannot be written (REASON); an existing file there is unchanged"``.
    """
    try:
        atomic_write(path, data)
    except OSError as exc:
        raise error(f"{os.fspath(path)}: cannot be written ({exc.strerror or exc}); "
                    "an existing file there is unchanged") from exc


def atomic_write(path: str | os.PathLike[str], data: bytes) -> None:
    """Replace ``path`` by ``data`` so that readers see the old or the new content, never
    a mix: write a temporary file in the same folder, fsync it, then ``os.replace``.

    A symbolic link is followed (its target is replaced, the link kept). An existing file
    keeps its permission bits.

    :param path: the destination file.
    :param data: the complete new content.
    :raises OSError: if the folder cannot be written; the destination is then unchanged.
    """
    dest = Path(os.path.realpath(path))
    tmp = dest.with_name(f".{dest.name}.{secrets.token_hex(6)}.tmp")
    # O_EXCL: never clobber a file that happens to have the temporary name.
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        if dest.exists():
            os.chmod(tmp, dest.stat().st_mode & 0o7777)
        os.replace(tmp, dest)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    try:
        # Persist the rename itself; folders cannot be opened this way on Windows.
        dir_fd = os.open(dest.parent, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(dir_fd)
    except OSError:
        pass
    finally:
        os.close(dir_fd)


def save_reward(
    path: str | os.PathLike[str],
    reward: Reward,
    inputs: InputSpace,
    metadata: Mapping[str, Any] | None = None,
) -> None:
    """Write ``reward`` to ``path`` as a reward file, atomically.

    Everything is validated and serialised before the disk is touched, so an invalid
    reward or metadata raises and leaves an existing file byte-identical.

    :param path: the destination (conventionally ``*.reward.json``).
    :param reward: a :class:`Tree` or :class:`HierarchicalReward`.
    :param inputs: the input names; every ``s_j`` must have ``j < inputs.size``.
    :param metadata: free JSON-serialisable data (version number, author, created-at, ...).
    :raises RewardError: if the reward, inputs or metadata are invalid, or the file cannot
        be written (the cause is chained).
    """
    data = reward_to_dict(reward, inputs, metadata)
    text = json.dumps(data, indent=2, ensure_ascii=False, allow_nan=False) + "\n"
    try:
        atomic_write(path, text.encode("utf-8"))
    except OSError as e:
        raise RewardError(f"reward file {os.fspath(path)}: cannot be written ({e.strerror or e})") from e
