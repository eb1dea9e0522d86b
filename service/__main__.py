"""Command line: ``python -m service serve|openapi|config-doc|version``.

    python -m service serve --host 0.0.0.0 --port 8000 --store /data
    python -m service openapi > openapi.yaml      # regenerate the published contract
    python -m service config-doc -o docs/configuration.md   # settings and estimator options
"""

from __future__ import annotations

import argparse
import json
import os
import sys

# flag -> settings field (environment variable CAS6D_<FIELD>)
_SERVE_FLAGS = [
    ("--host", "host", str, "bind address"),
    ("--port", "port", int, "TCP port"),
    ("--store", "store", str, "store directory"),
    ("--workers", "workers", int, "uvicorn worker processes"),
    ("--threads", "threads", int, "CPU worker threads per process"),
    ("--queue-size", "queue_size", int, "CPU jobs that may wait; more -> 503"),
    ("--estimator", "estimator", str, "estimator name (default nearest-view)"),
    ("--estimator-modules", "estimator_modules", str,
     "comma-separated modules to import first (they register estimators)"),
    ("--cache-size", "estimator_cache_size", int, "prepared estimators kept in memory"),
    ("--max-body-bytes", "max_body_bytes", int, "request body limit"),
    ("--max-image-pixels", "max_image_pixels", int, "per-image pixel limit"),
    ("--max-views", "max_views", int, "most support views per object"),
    ("--log-level", "log_level", str, "uvicorn log level"),
]


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m service", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    serve = sub.add_parser("serve", help="run the HTTP server (uvicorn)",
                           description="Run the HTTP server. Every flag can also be set as an "
                                       "environment variable CAS6D_<NAME> (e.g. CAS6D_STORE, "
                                       "CAS6D_API_KEY, CAS6D_MAX_BODY_BYTES); flags win.")
    for flag, field, typ, help_ in _SERVE_FLAGS:
        serve.add_argument(flag, dest=field, type=typ, default=None,
                           help=f"{help_} (env CAS6D_{field.upper()})")
    oa = sub.add_parser("openapi", help="print the OpenAPI document (YAML; --json for JSON)")
    oa.add_argument("--json", action="store_true", help="JSON instead of YAML")
    oa.add_argument("-o", "--output", help="write to this file instead of stdout")
    cd = sub.add_parser("config-doc", help="print the configuration reference (Markdown)")
    cd.add_argument("-o", "--output", help="write to this file instead of stdout")
    sub.add_parser("version", help="print the service version")
    return p


def openapi_document() -> dict:
    from .api.app import create_app

    return create_app(start=False).openapi()


def dump_yaml(doc: dict) -> str:
    try:
        import yaml
    except ImportError:  # JSON is valid YAML 1.2
        return json.dumps(doc, indent=2, sort_keys=False) + "\n"
    return yaml.safe_dump(doc, sort_keys=False, allow_unicode=True, width=100)


def _serve(args: argparse.Namespace) -> int:
    for _, field, _, _ in _SERVE_FLAGS:
        v = getattr(args, field)
        if v is not None:  # workers are separate processes: pass settings through the env
            os.environ[f"CAS6D_{field.upper()}"] = str(v)
    from pydantic import ValidationError

    from .estimators.base import OptionsError
    from .settings import Settings

    try:
        s = Settings()
    except ValidationError as exc:
        print(f"invalid settings:\n{exc}", file=sys.stderr)
        return 2
    try:  # the workers would each refuse them; stop here with the reason instead
        s.estimator_params()
    except KeyError as exc:
        print(f"invalid CAS6D_ESTIMATOR: {exc.args[0]}", file=sys.stderr)
        return 2
    except ImportError as exc:
        print(f"invalid CAS6D_ESTIMATOR_MODULES: {exc}", file=sys.stderr)
        return 2
    except OptionsError as exc:
        print(f"invalid CAS6D_ESTIMATOR_OPTIONS: {exc}", file=sys.stderr)
        return 2
    import uvicorn

    uvicorn.run("service.api.app:create_app", factory=True, host=s.host, port=s.port,
                workers=s.workers, log_level=s.log_level.lower(), proxy_headers=True,
                server_header=False, timeout_graceful_shutdown=10)
    return 0


def _emit(text: str, output: str | None) -> int:
    """Write a generated document to `output`, or to stdout."""
    if output:
        with open(output, "w", encoding="utf-8") as f:
            f.write(text)
    else:
        sys.stdout.write(text)
    return 0


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.cmd == "serve":
        return _serve(args)
    if args.cmd == "openapi":
        doc = openapi_document()
        return _emit(json.dumps(doc, indent=2) + "\n" if args.json else dump_yaml(doc),
                     args.output)
    if args.cmd == "config-doc":
        from .config_doc import configuration_markdown

        return _emit(configuration_markdown(), args.output)
    if args.cmd == "version":
        from . import __version__

        print(__version__)
        return 0
    return 2


if __name__ == "__main__":
    sys.exit(main())
