"""`python -m service`: run the service with uvicorn, configured from S2DHAND_* settings."""

from __future__ import annotations

import logging
import sys

import uvicorn
from pydantic import ValidationError

from service.app import create_app
from service.config import Settings


def main() -> int:
    try:
        settings = Settings()
    except ValidationError as exc:  # one line per bad variable, named as the user set it
        for err in exc.errors():
            name = "S2DHAND_" + "_".join(str(p) for p in err["loc"]).upper()
            print(f"error: {name}={err.get('input')!r}: {err['msg']}", file=sys.stderr)
        return 2
    logging.basicConfig(level=settings.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    app = create_app(settings)
    # uvicorn handles SIGTERM: stop accepting, let requests in flight finish (up to the
    # graceful timeout), then run the app's shutdown (which drains the batcher).
    uvicorn.run(app, host=settings.host, port=settings.port, log_level=settings.log_level,
                timeout_graceful_shutdown=settings.graceful_timeout_s, access_log=False)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
