"""The pairs that pycolmap's matchers would match, asked of pycolmap itself."""

from __future__ import annotations

import os
from pathlib import Path

import pycolmap

from ..errors import DatabaseError
from .validate import check_is_sqlite_file

PairingOptions = pycolmap.ExhaustivePairingOptions | pycolmap.SequentialPairingOptions
_PAIR_GENERATORS = {
    pycolmap.ExhaustivePairingOptions: pycolmap.ExhaustivePairGenerator,
    pycolmap.SequentialPairingOptions: pycolmap.SequentialPairGenerator,
}


def planned_pair_ids(path: str | os.PathLike[str], pairing: PairingOptions) -> set[int]:
    """Ids of the pairs that pycolmap's matcher would match under ``pairing``.

    Asks pycolmap's own pair generator rather than re-deriving its rules (sequential pairing
    depends on name order, overlap, quadratic overlap and rigs), so a resume check compares
    against exactly the pairs ``match_exhaustive`` / ``match_sequential`` would write.
    pycolmap opens the database, which writes its header: call it only on a database that the
    caller is about to match into anyway.
    """
    path = Path(path)
    check_is_sqlite_file(path)
    generator_type = _PAIR_GENERATORS[type(pairing)]
    try:
        with pycolmap.Database.open(path) as database:
            pairs = generator_type(pairing, database).all_pairs()
    except RuntimeError as error:
        raise DatabaseError(f"pycolmap cannot open {path}: {error}") from error
    return {pycolmap.image_pair_to_pair_id(image_id1, image_id2) for image_id1, image_id2 in pairs}
