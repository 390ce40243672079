"""One class names every path a study writes (submitit's habit), so a reader never has to guess a layout."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from pyarrow import fs as pafs


@dataclass(frozen=True)
class StorePaths:
    """Layout of a store (all relative to `root`, a local directory or a pyarrow.fs URI such as s3://bucket/x).

    episodes/study=S/task=T/family=F/part-<cell_id>.parquet   one part per replay cell
    train_log/study=S/task=T/part-<cell_id>.parquet           one part per train cell
    artifacts/sha256/ab/<digest>                              checkpoints, content-addressed
    manifests/<cell_id>.json                                  written last: the cell is committed
    attempts/<cell_id>/<attempt>.json                         one file per attempt (host, pid, start)
    studies/<study>.yaml                                      the spec text each run was given
    ledger.sqlite                                             the default ledger
    """

    root: str

    @classmethod
    def at(cls, root: str | Path) -> StorePaths:
        root = str(root)
        if "://" not in root:
            root = str(Path(root).expanduser().resolve())
        return cls(root.rstrip("/"))

    @property
    def is_local(self) -> bool:
        return "://" not in self.root

    def filesystem(self) -> tuple[pafs.FileSystem, str]:
        """The pyarrow filesystem and the root path inside it."""
        if self.is_local:
            return pafs.LocalFileSystem(), self.root
        return pafs.FileSystem.from_uri(self.root)

    def join(self, *parts: str) -> str:
        return "/".join([self.root, *parts])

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

    @property
    def ledger_url(self) -> str:
        if not self.is_local:
            raise ValueError(f"store {self.root} is not a local directory: pass --ledger URL for the ledger")
        return f"sqlite:///{self.root}/ledger.sqlite"
