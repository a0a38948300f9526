# USAD disagreement on the data and on the real paths of a morel.py policy (used for probe-it450-it490.md):
#   python benchmark/results/morel-pure-clip/disc_on_real_paths.py CHECKPOINT CONFIG   (from the repository root)
import sys, json, torch, numpy as np
sys.path.insert(0, "algorithms"); import morel
torch.set_num_threads(1)
ck = torch.load(sys.argv[1], weights_only=True); cfg = json.load(open(sys.argv[2]))
env = morel.make_env("hopper"); od, ad = 11, 3
model = morel.DynamicsEnsemble(od, ad, cfg["n_models"], cfg["model_hidden"], cfg["learn_reward"]); model.load_state_dict(ck["dynamics"])
policy = morel.GaussianMLPPolicy(od, ad, cfg["policy_hidden"], cfg["init_log_std"]); policy.load_state_dict(ck["policy"])
scale = torch.ones(od); scale[morel.N_POSITIONS["hopper"]:] = cfg["velocity_scale"]
data = morel.load_hdf5("datasets/data/offrl-hopper-pure-s0.hdf5")
obs = torch.as_tensor(data["observations"], dtype=torch.float32) * scale; act = torch.as_tensor(data["actions"], dtype=torch.float32)
with torch.no_grad():
    disc = torch.cat([morel.disagreement(model(o, a)[0]) for o, a in zip(obs.split(8192), act.split(8192))])
q = lambda x, ps: [round(float(torch.quantile(x[:1_000_000] if len(x) > 1_000_000 else x, p)), 4) for p in ps]
print("threshold", round(model.threshold.item(), 4), "data disc: mean", round(disc.mean().item(), 4), "std", round(disc.std().item(), 4),
      "mean+std", round((disc.mean() + disc.std()).item(), 4), "q50/90/99/99.9", q(disc[::10], [.5, .9, .99, .999]), "max", round(disc.max().item(), 4))
for i in range(3):
    o, _ = env.reset(seed=10_000 + 1000 * cfg["seed"] + i); d = []
    while True:
        s = torch.as_tensor(o, dtype=torch.float32) * scale
        with torch.no_grad():
            a = policy(s[None]).clamp(-1, 1); d.append(morel.disagreement(model(s[None], a)[0]).item())
        o, r, term, trunc, _ = env.step(a[0].numpy())
        if term or trunc: break
    d = torch.tensor(d)
    print(f"episode {i}: {len(d)} steps, disc on the real path: median {d.median():.4f}, q90 {torch.quantile(d, .9):.4f}, max {d.max():.4f} at step {int(d.argmax())}; last 50 steps: median {d[-50:].median():.4f}, max {d[-50:].max():.4f}; steps above mean+std of the data: {int((d > disc.mean() + disc.std()).sum())}, first at {int(torch.nonzero(d > disc.mean() + disc.std())[0]) if (d > disc.mean() + disc.std()).any() else None}")
