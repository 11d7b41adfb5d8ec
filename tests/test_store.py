"""pmrs.store: rows made on first read (decoded training images, cached renders), in memory
or in one file shared by the ranks of a machine. References: the source tensor the rows are
made from, plain eager decoding, and the fill calls that were (not) made."""

from __future__ import annotations

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

import pmrs
from pmrs.distributed import Context
from pmrs.store import LazyRows, image_rows

SRC = torch.arange(10 * 4 * 3, dtype=torch.float32).view(10, 4, 3)


def _rows(calls: list, **kw) -> LazyRows:
    def fill(rows):
        calls.append(list(rows))
        return {"a": SRC[rows], "s": SRC[rows].sum((1, 2)).double()}

    return LazyRows(10, {"a": ((4, 3), torch.float32), "s": ((), torch.float64)}, fill, **kw)


KEYS = [3, -1, slice(2, 7, 2), slice(None), [4, 1, 4], torch.tensor([9, 0, 9]),
        (torch.tensor([7, 7, 2]), torch.tensor([0, 3, 1]), torch.tensor([2, 0, 1])),
        (slice(1, 3), 2), ([], )]


@pytest.mark.parametrize("keep", [True, False])
@pytest.mark.parametrize("key", KEYS, ids=[str(i) for i in range(len(KEYS))])
def test_reads_index_like_the_source_tensor(key, keep):
    calls: list = []
    r = _rows(calls, keep=keep)
    got = r["a"][key]
    torch.testing.assert_close(got, SRC[key], rtol=0, atol=0)
    want_s = SRC.sum((1, 2)).double()[key[0] if isinstance(key, tuple) else key]
    torch.testing.assert_close(r["s"][key[0] if isinstance(key, tuple) else key], want_s,
                               rtol=0, atol=0)
    assert r["a"].shape == SRC.shape and len(r["a"]) == 10


def test_rows_are_made_once_in_first_named_order_and_reads_are_copies():
    calls: list = []
    r = _rows(calls)
    r["a"][[5, 2, 5, 8]]
    assert calls == [[5, 2, 8]]                     # missing rows, first-named, no repeats
    r["s"][torch.tensor([8, 1, 2])]
    assert calls == [[5, 2, 8], [1]]                # both fields made together; tensors sorted
    view = r["a"][2:4]                              # rows 2 (made) and 3 (missing)
    assert calls[-1] == [3]
    view.add_(100.0)                                # a read is a copy: the store is unchanged
    torch.testing.assert_close(r["a"][2:4], SRC[2:4], rtol=0, atol=0)
    assert r.made() == 5
    r.ensure_all()
    assert r.made() == 10 and calls[-1] == [0, 4, 6, 7, 9]
    n = len(calls)
    r["a"][:]
    assert len(calls) == n                          # nothing made again


def test_keep_false_makes_the_rows_of_every_read():
    calls: list = []
    r = _rows(calls, keep=False)
    r["a"][[1, 2]]
    r["a"][[2]]
    assert calls == [[1, 2], [2]] and r.made() == 0


def test_reset_starts_a_new_generation():
    calls: list = []
    r = _rows(calls)
    r["a"][[1, 2]]
    r.reset(1)
    assert r.made() == 0
    r["a"][[2]]
    r.reset(1)                                      # the same generation again: no reset
    assert r.made() == 1 and calls == [[1, 2], [2]]


def test_bad_reads_and_fills_raise():
    r = _rows([])
    with pytest.raises(IndexError, match="out of range for 10 rows"):
        r["a"][10]
    with pytest.raises(IndexError, match="out of range"):
        r["a"][torch.tensor([0, 11])]
    with pytest.raises(TypeError, match="boolean masks"):
        r["a"][torch.ones(10, dtype=torch.bool)]
    with pytest.raises(KeyError, match="no field 'b'"):
        r["b"]
    bad = LazyRows(3, {"a": ((2,), torch.float32)}, lambda rows: {"a": torch.zeros(1, 3)})
    with pytest.raises(ValueError, match=r"field 'a' has shape \(1, 3\), expected \(1, 2\)"):
        bad["a"][[0]]


def test_image_rows_equal_eager_decoding(tmp_path):
    root = tmp_path / "scene"
    pmrs.synthetic.write_dataset(root, seed=0, width=24, height=16, train_sequences=1,
                                 test_sequences=1, frames_per_sequence=6)
    scene = pmrs.data.load_scene("synthetic", root, world_dir=tmp_path)
    idx = [4, 0, 2]
    eager = scene.train.images(idx)
    u8 = (eager * 255.0).round_().clamp_(0, 255).to(torch.uint8)
    for of_u8 in (False, True):
        rows = image_rows(scene.train, idx, 10, hist_of_u8=of_u8, batch=2)
        assert torch.equal(rows["image"].all(), u8)
        want = pmrs.nerf.luminance_histogram(u8.float() / 255.0 if of_u8 else eager, 10)
        assert torch.equal(rows["hist"][[2, 0, 1]], want[[2, 0, 1]])


def _shared_worker(rank: int, world: int, init: str, folder: str, out: str) -> None:
    dist.init_process_group("gloo", init_method=init, rank=rank, world_size=world)
    try:
        ctx = Context(rank=rank, world=world, local_rank=rank, backend="gloo")
        calls: list = []
        r = _rows(calls, ctx=ctx, cache_dir=folder, name="t")
        assert r.shared
        if rank == 0:
            r["a"][[1, 3, 5]]
        dist.barrier()
        assert not r.path.exists()                  # unlinked once every rank mapped it
        # Rank 1 makes row 7 alone: rows 1, 3, 5 were made by rank 0.
        got = r["a"][[5, 3, 1] if rank == 0 else [5, 3, 1, 7]]
        dist.barrier()
        r.reset(2)                                  # the first rank to reset clears the rows
        dist.barrier()
        if rank == 1:
            r["a"][[0]]
        dist.barrier()
        r.reset(2)                                  # late: the generation is current
        made = r.made()
        torch.save({"calls": calls, "got": got, "made": made}, f"{out}/{rank}.pt")
        r.close()
    finally:
        dist.destroy_process_group()


def test_ranks_of_a_machine_share_one_file(tmp_path):
    """Two processes (gloo): a row made by one rank is read, not made again, by the other;
    the file is gone once both mapped it; a reset by the first rank to reach it holds for
    both."""
    init = f"file://{tmp_path / 'rdzv'}"
    cache = tmp_path / "cache"
    mp.start_processes(_shared_worker, args=(2, init, str(cache), str(tmp_path)), nprocs=2,
                       join=True, start_method="spawn")
    r0, r1 = (torch.load(tmp_path / f"{i}.pt") for i in range(2))
    assert r0["calls"] == [[1, 3, 5]] and r1["calls"] == [[7], [0]]
    torch.testing.assert_close(r0["got"], SRC[[5, 3, 1]], rtol=0, atol=0)
    torch.testing.assert_close(r1["got"], SRC[[5, 3, 1, 7]], rtol=0, atol=0)
    assert r0["made"] == r1["made"] == 1            # row 0 of generation 2
    assert list(cache.iterdir()) == []              # nothing left behind


def test_single_process_keeps_rows_in_memory(tmp_path):
    folder = tmp_path / "unused"
    r = _rows([], ctx=Context(), cache_dir=folder)
    r["a"][[0]]
    assert not r.shared and r.path is None and not folder.exists()
