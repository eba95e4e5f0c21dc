"""``svdag keys add|list|revoke``: the service's API keys (see :mod:`svdag_service.access.keys`)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from svdag_service.access.keys import ApiKey, KeyFile, KeyFileError, key_hash, new_key, parse_scopes
from svdag_service.settings import Settings


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    keys = subparsers.add_parser(
        "keys",
        help="add, list or revoke the service's API keys",
        description="API keys of the service, kept (as hashes) in SVDAG_KEYS_FILE, default "
        "keys.json in the data directory. Running services see a change at once.",
    )
    keys.add_argument("--data", type=Path, help="data directory (default SVDAG_DATA or ./data)")
    sub = keys.add_subparsers(dest="keys_command", metavar="ACTION", required=True)
    add = sub.add_parser("add", help="create a key; prints it once, alone on stdout")
    add.add_argument("name", help="the key's name (jobs and DAGs record it as their owner)")
    add.add_argument("--scopes", default="read,build", help="comma-separated: read, build, admin")
    add.add_argument("--max-depth", type=int, help="deepest build the key may ask for")
    add.add_argument("--max-jobs", type=int, help="its jobs queued or running at once")
    add.add_argument("--max-stored-bytes", type=int, help="bytes of stored DAGs it may own")
    add.set_defaults(func=run_add)
    listing = sub.add_parser("list", help="the keys' names, scopes and limits (never the keys)")
    listing.add_argument("--json", action="store_true", help="one JSON document")
    listing.set_defaults(func=run_list)
    revoke = sub.add_parser("revoke", help="remove a key: its requests get 401 at once")
    revoke.add_argument("name")
    revoke.set_defaults(func=run_revoke)


def _key_file(args: argparse.Namespace) -> KeyFile:
    settings = Settings().with_overrides(data=args.data)
    return KeyFile(settings.keys_path)


def _fail(message: str) -> int:
    print(f"svdag keys: {message}", file=sys.stderr)
    return 2


def run_add(args: argparse.Namespace) -> int:
    for option in ("max_depth", "max_jobs", "max_stored_bytes"):
        value = getattr(args, option)
        if value is not None and value < 0:
            return _fail(f"--{option.replace('_', '-')} must not be negative")
    key = new_key()
    try:
        record = ApiKey(
            name=args.name,
            sha256=key_hash(key),
            scopes=parse_scopes(args.scopes),
            max_depth=args.max_depth,
            max_jobs=args.max_jobs,
            max_stored_bytes=args.max_stored_bytes,
        )
        ApiKey.from_json(record.to_json())  # the checks a reader makes
        _key_file(args).add(record)
    except (KeyFileError, OSError) as exc:
        return _fail(str(exc))
    print(key)
    return 0


def run_list(args: argparse.Namespace) -> int:
    try:
        keys = _key_file(args).keys()
    except KeyFileError as exc:
        return _fail(str(exc))
    if args.json:
        entries = [{k: v for k, v in key.to_json().items() if k != "sha256"} for key in keys]
        print(json.dumps({"keys": entries}, indent=2))
        return 0
    for key in keys:
        limits = ", ".join(
            f"{name}={value}"
            for name, value in (
                ("max-depth", key.max_depth),
                ("max-jobs", key.max_jobs),
                ("max-stored-bytes", key.max_stored_bytes),
            )
            if value is not None
        )
        scopes = ",".join(sorted(s.value for s in key.scopes))
        print(f"{key.name}\t{scopes}\t{limits or 'no limits'}")
    return 0


def run_revoke(args: argparse.Namespace) -> int:
    try:
        removed = _key_file(args).revoke(args.name)
    except (KeyFileError, OSError) as exc:
        return _fail(str(exc))
    if not removed:
        return _fail(f"no key named {args.name!r}")
    print(f"revoked {args.name}", file=sys.stderr)
    return 0
