"""TLS, mutual TLS and bearer tokens for PolicyClient (the server's --tls_cert, --tls_client_ca
and --auth_tokens_file).

PEM arguments are either the PEM bytes themselves or a path (str or os.PathLike) to a PEM file.
The token travels as "authorization: Bearer TOKEN" metadata on every call, added by a channel
interceptor, so that it is sent over plaintext channels too (loopback, or a TLS-terminating
proxy); without TLS anyone on the path can read it.
"""
from __future__ import annotations

import collections
import os
from typing import Any, Callable, List, Optional, Sequence, Tuple, Union

import grpc

#: PEM bytes, or a path to a PEM file.
PemSource = Union[bytes, str, "os.PathLike[str]"]


def read_pem(source: Optional[PemSource], what: str) -> Optional[bytes]:
    """The PEM bytes of `source` (None stays None). A path that cannot be read raises
    FileNotFoundError/OSError naming `what`; content that is not PEM raises ValueError."""
    if source is None:
        return None
    if isinstance(source, (bytes, bytearray)):
        data = bytes(source)
    else:
        try:
            with open(os.fspath(source), "rb") as f:
                data = f.read()
        except OSError as e:
            raise type(e)(e.errno, f"{what}: cannot read {os.fspath(source)}: {e.strerror}") from None
    if b"-----BEGIN " not in data:
        raise ValueError(f"{what}: not PEM data")
    return data


def check_token(token: str) -> str:
    """A bearer token must be non-empty printable ASCII without whitespace (a header value)."""
    if not token or not all("!" <= c <= "~" for c in token):
        raise ValueError("token: must be non-empty printable ASCII without whitespace")
    return token


def channel_credentials(root_certificates: Optional[PemSource] = None,
                        private_key: Optional[PemSource] = None,
                        certificate_chain: Optional[PemSource] = None) -> grpc.ChannelCredentials:
    """SSL channel credentials: `root_certificates` verify the server (None: the system's
    roots); `private_key` + `certificate_chain` are this client's certificate for mutual TLS
    (both or neither)."""
    if (private_key is None) != (certificate_chain is None):
        raise ValueError("mutual TLS needs both private_key and certificate_chain")
    return grpc.ssl_channel_credentials(
        root_certificates=read_pem(root_certificates, "root_certificates"),
        private_key=read_pem(private_key, "private_key"),
        certificate_chain=read_pem(certificate_chain, "certificate_chain"))


class _CallDetails(collections.namedtuple(
        "_CallDetails", ("method", "timeout", "metadata", "credentials", "wait_for_ready",
                         "compression")), grpc.ClientCallDetails):
    pass


class BearerToken(grpc.UnaryUnaryClientInterceptor, grpc.UnaryStreamClientInterceptor,
                  grpc.StreamUnaryClientInterceptor, grpc.StreamStreamClientInterceptor):
    """Adds "authorization: Bearer TOKEN" to every call of the channel it intercepts."""

    def __init__(self, token: str) -> None:
        self._header: Tuple[str, str] = ("authorization", "Bearer " + check_token(token))

    def _details(self, d: grpc.ClientCallDetails) -> _CallDetails:
        metadata: List[Tuple[str, Any]] = list(d.metadata or ())
        metadata.append(self._header)
        return _CallDetails(d.method, d.timeout, metadata, d.credentials,
                            getattr(d, "wait_for_ready", None), getattr(d, "compression", None))

    def _intercept(self, continuation: Callable[..., Any], details: grpc.ClientCallDetails,
                   request: Any) -> Any:
        return continuation(self._details(details), request)

    intercept_unary_unary = _intercept
    intercept_unary_stream = _intercept
    intercept_stream_unary = _intercept
    intercept_stream_stream = _intercept


def make_channel(address: str, options: Sequence[Tuple[str, Any]], tls: bool = False,
                 root_certificates: Optional[PemSource] = None,
                 private_key: Optional[PemSource] = None,
                 certificate_chain: Optional[PemSource] = None,
                 server_name: Optional[str] = None) -> grpc.Channel:
    """A secure channel when `tls` or any TLS argument is given (`server_name`: the name the
    server's certificate must carry instead of the address's host), else an insecure one."""
    if not (tls or root_certificates is not None or private_key is not None
            or certificate_chain is not None or server_name):
        return grpc.insecure_channel(address, options=list(options))
    opts = list(options)
    if server_name:
        opts.append(("grpc.ssl_target_name_override", server_name))
    creds = channel_credentials(root_certificates, private_key, certificate_chain)
    return grpc.secure_channel(address, creds, options=opts)
