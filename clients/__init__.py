"""Python client and command line for the HTTP API (httpx only: no numpy needed to import it).

    from clients import Client
    with Client("http://127.0.0.1:8000", token=...) as c:
        print(c.pose("left.png", "right.png").fused.view1_mm)
"""

from clients import errors, models
from clients.calls import Pair
from clients.client import DEFAULT_URL, AsyncClient, Client
from clients.errors import ClientError, ServiceError, Unreachable
from clients.inputs import pack_pairs

__all__ = ["Client", "AsyncClient", "Pair", "pack_pairs", "errors", "models", "ClientError", "ServiceError",
           "Unreachable", "DEFAULT_URL"]
