"""One class names every path a study writes (submitit's habit), so a reader never has to guess a layout."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from urllib.parse import urlsplit

from pyarrow import fs as pafs

from pgsim.errors import StoreError

# Where pgsim takes what an S3 URI must not carry: the standard AWS environment/config of each node.
CREDENTIALS_HINT = ("the AWS environment/config (AWS_ACCESS_KEY_ID / AWS_SECRET_ACCESS_KEY, AWS_PROFILE or an "
                    "instance role)")
OPTIONS_HINT = "the AWS environment/config (AWS_ENDPOINT_URL, AWS_DEFAULT_REGION)"
FORMAT_MARKER = "pgsim-store.json"
STORE_FORMAT = 3
"""The store's layout version, in the marker file. 3: the shared cell pool (content-addressed cells with no study
in their ids or rows, studies as study_cells selections). Stores before it had no marker."""
CREDENTIAL_WORDS = ("access_key", "secret", "session_token", "token", "password", "credential")




def _parse_object_store_uri(uri: str) -> str:
    """`s3://bucket/prefix` with no trailing slash; anything else a URI could carry is refused, without echoing it.

    The URI names a place only: credentials, endpoint and region come from the AWS environment/config that every
    node of a cluster has (as with instance roles), so the URI can be stored, logged and shown safely.
    """
    parts = urlsplit(uri)
    if parts.scheme != "s3":
        raise StoreError(f"store {parts.scheme}://...: unsupported scheme; a store is a local directory or "
                         "s3://bucket/prefix")
    bucket = parts.netloc.rsplit("@", 1)[-1]
    shown = f"s3://{bucket}{parts.path}".rstrip("/")
    query_keys = [item.split("=", 1)[0].lower() for item in parts.query.split("&") if item]
    if "@" in parts.netloc or any(word in key for key in query_keys for word in CREDENTIAL_WORDS):
        raise StoreError(f"store {shown}: the URI carries credentials; pass just {shown} and put them in "
                         f"{CREDENTIALS_HINT}")
    if parts.query or parts.fragment:
        options = ", ".join(query_keys) or "#fragment"
        raise StoreError(f"store {shown}: the URI carries options ({options}); pass just {shown} and set them in "
                         f"{OPTIONS_HINT}")
    if not bucket or ":" in bucket:
        raise StoreError(f"store {shown}: expected s3://bucket/prefix (an endpoint goes in AWS_ENDPOINT_URL)")
    return shown


@dataclass(frozen=True)
class StorePaths:
    """Layout of a store (all relative to `root`, a local directory or s3://bucket/prefix).

    pgsim-store.json                                      the store format ({"format": 3}), written first
    episodes/task=T/family=F/part-<cell_id>.parquet       one part per replay cell (no study: cells are shared)
    train_log/task=T/part-<cell_id>.parquet               one part per train cell (one segment of a run)
    study_cells/study=S/part-<digest>.parquet             which cells study S has (cell_id, kind)
    artifacts/sha256/ab/<digest>                          checkpoints, content-addressed
    manifests/<cell_id>.json                              written last: the cell is committed
    attempts/<cell_id>/<attempt>.json                     one file per attempt (host, pid, start)
    studies/<study>.yaml, studies/<study>.json            the spec text a run was given; its source path
    ledger.sqlite                                         the default ledger (local stores only)
    """

    root: str

    @classmethod
    def at(cls, root: str | Path) -> StorePaths:
        root = str(root)
        if "://" not in root:
            return cls(str(Path(root).expanduser().resolve()).rstrip("/") or "/")
        return cls(_parse_object_store_uri(root))

    @property
    def is_local(self) -> bool:
        return "://" not in self.root

    @property
    def bucket(self) -> str:
        """The S3 bucket of an object-store root ('' for a local store)."""
        return "" if self.is_local else self.root.split("://", 1)[1].split("/", 1)[0]

    def filesystem(self) -> tuple[pafs.FileSystem, str]:
        """The pyarrow filesystem and the root path inside it.

        For S3, `from_uri` of the bucket: it reads the standard AWS environment and config (AWS_ENDPOINT_URL
        included, which the plain S3FileSystem constructor ignores) and, with a region configured, makes no request.
        The prefix is appended as is (a key may hold spaces or quotes, which a URI may not).
        """
        if self.is_local:
            return pafs.LocalFileSystem(), self.root
        filesystem, _ = pafs.FileSystem.from_uri(f"s3://{self.bucket}")
        return filesystem, self.root.split("://", 1)[1]

    def join(self, *parts: str) -> str:
        return "/".join([self.root, *parts])

    def inside(self, path: str) -> str:
        """A path under the root as the store names it wherever it lives ('episodes/task=.../part-....parquet')."""
        prefix = self.root.rstrip("/") + "/"
        if not path.startswith(prefix):
            raise ValueError(f"{path} is not inside the store {self.root}")
        return path[len(prefix):]

    def part(self, table: str, partitions: dict[str, str], cell_id: str) -> str:
        folders = [f"{key}={value}" for key, value in partitions.items()]
        return self.join(table, *folders, f"part-{cell_id}.parquet")

    def table_glob(self, table: str) -> str:
        return self.join(table, "**", "*.parquet")

    def artifact(self, digest: str) -> str:
        return self.join("artifacts", "sha256", digest[:2], digest)

    def manifest(self, cell_id: str) -> str:
        return self.join("manifests", f"{cell_id}.json")

    def attempts(self, cell_id: str) -> str:
        return self.join("attempts", cell_id)

    def study_spec(self, study: str) -> str:
        return self.join("studies", f"{study}.yaml")

    def study_record(self, study: str) -> str:
        """Where the spec came from and how many cells it has (beside the spec text)."""
        return self.join("studies", f"{study}.json")

    def study_cells(self, study: str) -> str:
        """The folder of one study's study_cells part(s)."""
        return self.join("study_cells", f"study={study}")

    @property
    def format_marker(self) -> str:
        return self.join(FORMAT_MARKER)

    @property
    def ledger_path(self) -> Path:
        """The default ledger's SQLite file; an object store has none (SQLite needs a local file with locks)."""
        if not self.is_local:
            raise StoreError(f"store {self.root} is not a local directory, so it holds no ledger: pass --ledger URL "
                             "(e.g. postgresql://user@host/db, or sqlite:////path/ledger.sqlite on the driver's disk)")
        return Path(self.root) / "ledger.sqlite"

    @property
    def ledger_url(self) -> str:
        return f"sqlite:///{self.ledger_path}"
