"""A one-rank process group (nccl on CUDA, gloo on the CPU): an all-reduce and one DDP step."""

from __future__ import annotations

from typing import TYPE_CHECKING

from ..util import free_port, now

if TYPE_CHECKING:
    from ..runner import Runner, Section


def child_ddp(args: dict, result: dict, save) -> None:
    import datetime as dt

    import torch
    import torch.distributed as tdist

    from cnstrain.losses import servo_loss
    from cnstrain.model import CNSNet, ModelConfig

    cuda = args["cuda"]
    if args.get("threads"):
        torch.set_num_threads(args["threads"])
    backend = "nccl" if cuda else "gloo"
    dev = torch.device("cuda", 0) if cuda else torch.device("cpu")
    result.update(backend=backend, stage="init_process_group")
    save()
    if cuda:
        torch.cuda.set_device(0)
    t0 = now()
    tdist.init_process_group(backend, init_method=f"tcp://127.0.0.1:{args['port']}", rank=0, world_size=1,
                             timeout=dt.timedelta(seconds=60))
    result["init_s"] = now() - t0
    if cuda:
        v = torch.cuda.nccl.version()
        result["nccl_version"] = ".".join(map(str, v)) if isinstance(v, tuple) else str(v)
    result["stage"] = "all_reduce"
    save()
    x = torch.arange(1 << 20, dtype=torch.float32, device=dev)
    tdist.all_reduce(x)
    result["all_reduce_ok"] = bool(torch.equal(x, torch.arange(1 << 20, dtype=torch.float32, device=dev)))
    result["stage"] = "DistributedDataParallel step"
    save()
    torch.manual_seed(0)
    model = CNSNet(ModelConfig(image_size=64, width=64, depth=1, heads=2, matching_layers=("self", "cross"),
                               anchors=4, fine_width=16, controller_width=64, controller_depth=1)).to(dev)
    ddp = torch.nn.parallel.DistributedDataParallel(model, device_ids=[0] if cuda else None)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    img = torch.randint(0, 256, (4, 3, 64, 64), dtype=torch.uint8, device=dev)
    loss = servo_loss(ddp(img, img.flip(0)), torch.randn(4, 6, device=dev))[0]
    loss.backward()
    grads_ok = all(p.grad is not None and bool(torch.isfinite(p.grad).all()) for p in model.parameters())
    opt.step()
    if cuda:
        torch.cuda.synchronize()
    tdist.destroy_process_group()
    result.update(stage="done", ddp_step_ok=bool(grads_ok and torch.isfinite(loss)), ok=True)
    save()


def section_ddp(run: Runner, sec: Section):
    r = sec.results
    if not run.cuda:
        sec.skip("nccl", run.cuda_reason + " (ran gloo on the CPU)")
    import torch

    res = run.child(sec, "ddp", {"cuda": run.cuda, "port": free_port(), "threads": torch.get_num_threads()})
    r.update(res.result)
    r["child_s"] = round(res.seconds, 2)
    if res.problem():
        r["problem"] = res.problem()
    run.checks["ddp_" + ("nccl" if run.cuda else "gloo")] = bool(res.ok and res.result.get("ok"))
    return "ok" if res.ok else "error"
