"""vla_client's TLS, mutual TLS and token options against the real vla-server, with a
throwaway PKI made by tests/e2e/make_test_pki.sh (openssl CLI): the right certificate and token
work (PEM as paths and as bytes); no token or a wrong one is UnauthenticatedError; an untrusted
client certificate and a plaintext client are UnavailableError; another identity's session is
NotFoundError; bad PEM arguments and tokens fail before any call."""
from __future__ import annotations

import pathlib
import subprocess
from typing import Dict, Iterator

import numpy as np
import pytest

import vla_client
from conftest import REPO, running_server
from vla_client import security

ALICE = "alice-0123456789-abcdef"
BOB = "bob-0123456789-abcdef-xyz"


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> pathlib.Path:
    out = tmp_path_factory.mktemp("pki")
    subprocess.run(["bash", str(REPO / "tests" / "e2e" / "make_test_pki.sh"), str(out)],
                   check=True, timeout=60)
    (out / "tokens.txt").write_text(f"# test tokens\nalice {ALICE}\nbob {BOB}\n")
    return out


@pytest.fixture(scope="module")
def secure_server(pki: pathlib.Path) -> Iterator[str]:
    """A server with TLS, client certificates required, and bearer tokens."""
    with running_server([f"--tls_cert={pki / 'server.pem'}", f"--tls_key={pki / 'server.key'}",
                         f"--tls_client_ca={pki / 'ca.pem'}",
                         f"--auth_tokens_file={pki / 'tokens.txt'}"]) as address:
        yield address


def tls_args(pki: pathlib.Path, cert: str = "client-a") -> Dict[str, pathlib.Path]:
    return {"root_certificates": pki / "ca.pem", "private_key": pki / f"{cert}.key",
            "certificate_chain": pki / f"{cert}.pem"}


def frame(t: int) -> np.ndarray:
    img = np.full((96, 128, 3), 40, dtype=np.uint8)
    img[20:50, 10 + 4 * t:40 + 4 * t] = (250, 250, 40)
    return img


def test_tls_client_certificate_and_token_run_an_episode(secure_server, pki):
    with vla_client.PolicyClient(secure_server, timeout_s=30, token=ALICE,
                                 **tls_args(pki)) as client:
        client.wait_ready(20)
        info = client.info()
        with client.start_episode("pick up the red block",
                                  unnorm_key=info.default_unnorm_key or info.unnorm_keys[0]) as ep:
            results = [ep.step(frame(t)) for t in range(2)]
    assert [r.timestep for r in results] == [0, 1]
    assert ep.summary is not None and ep.summary.steps == 2


def test_pem_bytes_and_server_name(secure_server, pki):
    pem = {k: v.read_bytes() for k, v in tls_args(pki).items()}
    with vla_client.PolicyClient(secure_server, timeout_s=30, token=ALICE,
                                 server_name="localhost", **pem) as client:
        assert client.info().action_dim == 7
    with vla_client.PolicyClient(secure_server, timeout_s=30, token=ALICE,
                                 server_name="not-this-server.example", **pem) as client:
        with pytest.raises(vla_client.UnavailableError):
            client.info()


@pytest.mark.parametrize("token", [None, "wrong-token-0123456789", "A" + ALICE[1:]])
def test_missing_or_wrong_token_is_unauthenticated(secure_server, pki, token):
    with vla_client.PolicyClient(secure_server, timeout_s=30, token=token,
                                 **tls_args(pki)) as client:
        with pytest.raises(vla_client.UnauthenticatedError) as e:
            client.info()
        assert e.value.code.name == "UNAUTHENTICATED"
        with pytest.raises(vla_client.UnauthenticatedError):
            client.start_episode("pick up the red block")


def test_untrusted_certificate_and_plaintext_are_refused(secure_server, pki):
    for kwargs in (tls_args(pki, "rogue"),                          # CA the server does not trust
                   {"root_certificates": pki / "ca.pem"},          # no client certificate
                   {}):                                             # plaintext
        with vla_client.PolicyClient(secure_server, timeout_s=10, token=ALICE,
                                     **kwargs) as client:
            with pytest.raises(vla_client.UnavailableError):
                client.info()
    # ... and the server still serves the right caller.
    with vla_client.PolicyClient(secure_server, timeout_s=30, token=ALICE,
                                 **tls_args(pki)) as client:
        assert client.info().action_dim == 7


def test_another_identity_gets_not_found_for_a_session(secure_server, pki):
    with vla_client.PolicyClient(secure_server, timeout_s=30, token=ALICE,
                                 **tls_args(pki)) as alice, \
            vla_client.PolicyClient(secure_server, timeout_s=30, token=BOB,
                                    **tls_args(pki, "client-b")) as bob:
        info = alice.info()
        ep = alice.start_episode("pick up the red block",
                                 unnorm_key=info.default_unnorm_key or info.unnorm_keys[0])
        ep.step(frame(0))
        stolen = vla_client.Episode(bob, ep.started)  # bob knows the session id
        stolen.timestep = 1
        with pytest.raises(vla_client.NotFoundError) as e:
            stolen.step(frame(1))
        assert "unknown session" in e.value.message
        with pytest.raises(vla_client.NotFoundError):
            stolen.end()
        assert ep.step(frame(1)).timestep == 1  # alice's session did not move
        assert ep.end().steps == 2


def test_bad_security_arguments_fail_before_any_call(pki, tmp_path):
    with pytest.raises(FileNotFoundError, match="root_certificates"):
        vla_client.PolicyClient("127.0.0.1:1", root_certificates=tmp_path / "missing.pem")
    (tmp_path / "garbage.pem").write_text("not a certificate\n")
    with pytest.raises(ValueError, match="private_key: not PEM"):
        vla_client.PolicyClient("127.0.0.1:1", root_certificates=pki / "ca.pem",
                                private_key=tmp_path / "garbage.pem",
                                certificate_chain=pki / "client-a.pem")
    with pytest.raises(ValueError, match="both private_key and certificate_chain"):
        vla_client.PolicyClient("127.0.0.1:1", private_key=pki / "client-a.key")
    for token in ("", "has space-0123456789", "new\nline-0123456789", "caf\u00e9-0123456789"):
        with pytest.raises(ValueError, match="token"):
            vla_client.PolicyClient("127.0.0.1:1", token=token)
    assert security.check_token(ALICE) == ALICE
