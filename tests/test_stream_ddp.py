"""ClipStream under a real torch.distributed process group: rank and world size come from it."""

import json
import socket

import torch.distributed as dist
import torch.multiprocessing as mp

from conftest import toy_scene
from dynamicverse import write_dataset


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _worker(rank: int, world_size: int, port: int, root: str, out: str) -> None:
    from dynamicverse.loaders import ClipStream

    dist.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=world_size)
    try:
        stream = ClipStream(root, 2, stride=1, seed=4, modalities=["rgb"])
        items = [[item["scene_id"], int(item["frame_index"][0])] for item in stream]
        with open(f"{out}/rank{rank}.json", "w") as f:
            json.dump({"rank": stream.rank, "world_size": stream.world_size, "items": items}, f)
    finally:
        dist.destroy_process_group()


def test_rank_and_world_size_default_to_torch_distributed(tmp_path):
    root = tmp_path / "ds"
    write_dataset([toy_scene(f"s{i}", num_frames=5, seed=i) for i in range(4)], root, max_shard_bytes=40_000)
    mp.spawn(_worker, args=(2, _free_port(), str(root), str(tmp_path)), nprocs=2, join=True)
    results = [json.loads((tmp_path / f"rank{r}.json").read_text()) for r in range(2)]
    assert [(r["rank"], r["world_size"]) for r in results] == [(0, 2), (1, 2)]
    a, b = ({tuple(i) for i in r["items"]} for r in results)
    assert len(results[0]["items"]) == len(results[1]["items"]) == 8  # 4 scenes x 4 clips, split evenly
    assert not a & b and len(a | b) == 16
