"""The ``coopenv`` command line.

    coopenv demo                    the main job: baselines and the shipped PPO policy at three link rates
    coopenv evaluate --policy P     one policy (or --all baselines, and P beside them; --clairvoyant adds the
                                    evaluation-only bound that tries request sets on the environment itself) over
                                    fixed-seed episodes
    coopenv train-policy --out DIR  PPO with parameter sharing (SB3, or RLlib on Ray); saves DIR/policy.pt
                                    (--init P: start from policy P's weights)
    coopenv export ...              record live scenes as OPV2V folders (coopenv.cli)
    coopenv coop-synth ...          regenerate the coop-synth benchmark (coopenv.cli)

It lives here, at the top of the package stack (policies -> coopenv -> perception), because its demo,
training and evaluation use the policies; the scene commands come from :mod:`coopenv.cli`.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Callable, Sequence

from coopenv import cli as scene_commands
from coopenv.backends import DEFAULT_DETECTOR
from coopenv.baselines import make_policy
from coopenv.baselines import policy_names as baseline_names
from coopenv.conditions import PRESETS
from coopenv.config import DEFAULT_MEMORY, LATE_MERGES, MAP_COMPENSATIONS, MAX_MEMORY
from perception.evaluation.conventions import CONVENTIONS

__all__ = ["main"]


def _number(low: float, high: float = math.inf, low_open: bool = False) -> Callable[[str], float]:
    """An argparse ``type``: a finite float from ``low`` (excluded if ``low_open``) to ``high``; argparse names the
    option in its error, before anything runs (a NaN discount would otherwise crash training midway)."""
    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be a number, got {text!r}") from None
        if not math.isfinite(value) or value < low or (low_open and value == low) or value > high:
            span = f"{'(' if low_open else '['}{low:g}, {high:g}]" if math.isfinite(high) else \
                f"{'>' if low_open else '>='} {low:g}"
            raise argparse.ArgumentTypeError(f"must be a finite number {span}, got {text!r}")
        return value
    return parse


def _count(text: str) -> int:
    """An argparse ``type``: an integer >= 1."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def _add_policy_commands(commands) -> None:
    demo = commands.add_parser("demo", help="baselines and the shipped PPO policy at three link rates (main job)")
    demo.add_argument("--detector", default=DEFAULT_DETECTOR, help=f"detector backend (default {DEFAULT_DETECTOR})")
    demo.add_argument("--policy", default=None, help="a shipped policy name or a policy file (default: shipped)")
    demo.add_argument("--no-policy", action="store_true", help="baselines only")
    demo.add_argument("--episodes", type=int, default=3, help="fixed-seed episodes (default 3)")
    demo.add_argument("--frames", type=int, default=60, help="frames per episode (default 60)")
    demo.add_argument("--out", default="coopenv-demo", help="folder for results.csv / results.md / pareto.png")

    evaluate = commands.add_parser("evaluate", help="AP, bytes and drops of a policy over fixed-seed episodes")
    evaluate.add_argument("--policy", default=None,
                          help="a baseline name, clairvoyant, a shipped policy or a policy file (default knapsack)")
    evaluate.add_argument("--all", action="store_true",
                          help="every baseline, and --policy beside them if it names another policy")
    evaluate.add_argument("--clairvoyant", action="store_true",
                          help="also the clairvoyant bound (coopenv.clairvoyant: per frame it previews tens of request "
                               "sets on the environment, each a fusion: slow with a learned detector)")
    evaluate.add_argument("--horizon", type=int, default=1, choices=range(1, 11), metavar="FRAMES",
                          help="the clairvoyant's lookahead: each frame's candidates stepped, then FRAMES - 1 frames "
                               "of the best rule (1 to 10; default 1: each frame on its own)")
    evaluate.add_argument("--budget", nargs="+", default=["cv2x-7.2"], help="link presets or byte counts")
    evaluate.add_argument("--detector", default=DEFAULT_DETECTOR)
    evaluate.add_argument("--scenario", default="intersection")
    evaluate.add_argument("--data-dir", default=None, help="a recording to replay instead of live traffic")
    evaluate.add_argument("--conditions", default="v2x-vit", choices=sorted(PRESETS),
                          help="channel conditions (default v2x-vit: localisation noise, data one frame old)")
    _channel_arguments(evaluate)
    evaluate.add_argument("--episodes", type=int, default=3)
    evaluate.add_argument("--frames", type=int, default=60)
    evaluate.add_argument("--seed", type=int, default=1000)
    evaluate.add_argument("--conventions", default="coopenv", choices=CONVENTIONS,
                          help="how AP is scored: coopenv (default: every agent on what any CAV sees) or opencood "
                               "(OpenCOOD's: one ego a frame, its ground truth and range, frame-order AP)")
    evaluate.add_argument("--csv", default=None, help="also write the table as CSV here")
    evaluate.add_argument("--plot", default=None, help="also write a Pareto plot (PNG) here")

    render = commands.add_parser("render-episode",
                                 help="one episode as a video (.mp4 or .gif): who asked whom for what")
    render.add_argument("--policy", default="where2comm", help="a baseline name, a shipped policy or a policy file")
    render.add_argument("--out", required=True, help="the video file, ending in .mp4 or .gif")
    render.add_argument("--detector", default=DEFAULT_DETECTOR)
    render.add_argument("--budget", default="cv2x-7.2", help="a link preset or a byte count")
    render.add_argument("--scenario", default="intersection")
    render.add_argument("--conditions", default="v2x-vit", choices=sorted(PRESETS), help="channel conditions")
    _channel_arguments(render)
    render.add_argument("--frames", type=int, default=30, help="frames of the episode (default 30)")
    render.add_argument("--seed", type=int, default=1000)
    render.add_argument("--fps", type=float, default=10.0, help="video frames per second (default 10, real time)")

    train = commands.add_parser("train-policy", help="train a PPO policy shared by every CAV (SB3 or RLlib)")
    train.add_argument("--out", required=True, help="folder for policy.pt, TensorBoard logs and (SB3) checkpoints")
    train.add_argument("--engine", default="sb3", choices=("sb3", "rllib"),
                       help="sb3 (default): SB3 + SuperSuit in this process; rllib: RLlib's PPO on Ray's env runners, "
                            "here or on a cluster (needs coopenv[rllib]); both save the same policy format")
    train.add_argument("--num-env-runners", type=int, default=None,
                       help="rllib: env runners, one CPU each (default 1; 0 samples in this process)")
    train.add_argument("--address", default=None,
                       help="rllib: a running Ray cluster (HOST:PORT of `ray start --head`; default: Ray on this "
                            "machine)")
    train.add_argument("--timesteps", type=int, default=100_000)
    train.add_argument("--detector", default=DEFAULT_DETECTOR)
    train.add_argument("--budget", nargs="+", default=["cv2x-7.2"],
                       help="link presets or byte counts; with several, the environment copies cycle through them")
    train.add_argument("--scenario", default="intersection")
    train.add_argument("--conditions", default="v2x-vit", choices=sorted(PRESETS), help="channel conditions")
    _channel_arguments(train)
    train.add_argument("--frames", type=int, default=60, help="frames per training episode")
    train.add_argument("--scenes", type=int, default=16, help="pool of pre-rolled training scenes (episode seeds)")
    train.add_argument("--envs", type=int, default=None,
                       help="environment copies (default: one per budget, >= 2); rllib: per env runner (default: "
                            "enough for one per budget)")
    train.add_argument("--seed", type=int, default=0)
    train.add_argument("--n-steps", type=_count, default=128,
                       help="PPO rollout length per agent slot (default 128; SB3's 2048 times every slot is huge)")
    train.add_argument("--gamma", type=_number(0.0, 1.0), default=0.99,
                       help="discount in [0, 1]; per receiver and without a memory a request changes no later "
                            "reward, so 0 (a contextual bandit) is exact there (--per-receiver --memory 0); the "
                            "default shared medium and memory give requests later consequences")
    train.add_argument("--learning-rate", type=_number(0.0, low_open=True), default=3e-4, help="> 0")
    train.add_argument("--ent-coef", type=_number(0.0), default=0.0, help="entropy bonus, >= 0")
    train.add_argument("--init", default=None,
                       help="sb3: start from this policy's weights (a shipped name or a policy file for the same "
                            "spaces): fine-tuning, or going on from an earlier run's policy.pt")
    train.add_argument("--imitate", default=None, choices=baseline_names(),
                       help="sb3: first clone this baseline's actions (and the returns they get) on the training "
                            "scenes, then refine with PPO (policies.imitation)")
    train.add_argument("--threads", type=int, default=None,
                       help="sb3: torch CPU threads (default 1: the environment's detector runs small convolutions, "
                            "which a second thread slows down as soon as another job shares the cores)")
    train.add_argument("--processes", type=int, default=None,
                       help="sb3: worker processes the environment copies step in (default 1: all in this process; "
                            "at most --envs), each with its own detector and episode cache: one per core")


def _policy(name: str, horizon: int = 1):
    """The policy ``--policy`` names; a file that is not a valid policy ends the command with its named error."""
    from coopenv.clairvoyant import CLAIRVOYANT, Clairvoyant
    from policies.pretrained import load_pretrained_policy

    if name == CLAIRVOYANT:
        return Clairvoyant(horizon=horizon)
    if name in baseline_names():
        return make_policy(name)
    try:
        return load_pretrained_policy(name)
    except (ValueError, OSError) as error:
        raise SystemExit(f"coopenv: --policy: {error}") from None


def _run_demo(args) -> int:
    from policies.compare import markdown_table
    from policies.demo import run_demo
    from policies.pretrained import DEFAULT_POLICY, policy_names

    start = time.perf_counter()
    policy = None if args.no_policy else (args.policy or DEFAULT_POLICY)
    if policy == DEFAULT_POLICY and DEFAULT_POLICY not in policy_names():
        print(f"No PPO policy is shipped yet ({DEFAULT_POLICY!r}); comparing the baselines only.")
        policy = None
    from policies.sb3 import PolicyMismatchError

    try:
        results = run_demo(args.detector, policy, episodes=args.episodes, frames=args.frames, out=args.out)
    except PolicyMismatchError as error:
        raise SystemExit(f"coopenv demo: --policy: {error}") from None
    print(f"\nDetector {args.detector}, intersection, 4 CAVs, {args.episodes} episodes x {args.frames} frames "
          f"(seeds 1000-{999 + args.episodes}); AP in percent, kB and Mbit/s received per vehicle per frame:\n")
    print(markdown_table(results))
    print(f"\nWrote {args.out}/results.csv, results.md, pareto.png, episode.gif "
          f"({time.perf_counter() - start:.0f} s)")
    return 0


def _channel_arguments(parser) -> None:
    """The medium, the receivers' memory and how they treat late partner data (coopenv.config.ChannelConfig and
    DetectorChoice)."""
    parser.add_argument("--per-receiver", action="store_true",
                        help="a budget per receiver instead of the default shared medium (one medium for the CAVs "
                             "in range: broadcasts once, queues what a frame cannot carry)")
    parser.add_argument("--memory", type=int, default=DEFAULT_MEMORY, choices=range(MAX_MEMORY + 1),
                        metavar="FRAMES", help=f"frames a receiver fuses a partner's last message again (0 to "
                                               f"{MAX_MEMORY}; default {DEFAULT_MEMORY})")
    parser.add_argument("--no-box-compensation", action="store_true",
                        help="merge partners' boxes where they were captured, not moved by their tracks' velocity")
    parser.add_argument("--late-merge", default="own-first", choices=LATE_MERGES,
                        help="own-first (default: partners' boxes fill in what the receiver missed) or score "
                             "(NMS by score over all, OpenCOOD's late fusion)")
    parser.add_argument("--no-box-alignment", action="store_true",
                        help="place partners' boxes at their reported poses, not moved onto the receiver's "
                             "detections of the objects both found")
    parser.add_argument("--map-compensation", default="auto", choices=MAP_COMPENSATIONS,
                        help="feature-flow: late maps extrapolated by the change they carry (twice the bytes); "
                             "object-motion: their object cells moved by velocity x age; none; auto (default): "
                             "feature-flow where the detector can")


def _channel_config(args) -> dict:
    return {"shared_channel": not args.per_receiver, "memory": args.memory,
            "box_compensation": not args.no_box_compensation, "late_merge": args.late_merge,
            "box_alignment": not args.no_box_alignment, "map_compensation": args.map_compensation}


def _run_evaluate(args) -> int:
    from coopenv.clairvoyant import CLAIRVOYANT, Clairvoyant
    from policies.compare import markdown_table, pareto_plot, sweep, write_csv
    from policies.sb3 import PolicyMismatchError

    budgets = [int(b) if b.isdigit() else b for b in args.budget]
    if args.all:
        policies = {n: make_policy(n) for n in baseline_names()}
        if args.policy is not None and args.policy not in policies:
            policies[args.policy] = _policy(args.policy, args.horizon)
    else:
        name = args.policy or "knapsack"
        policies = {name: _policy(name, args.horizon)}
    if args.clairvoyant:
        policies[CLAIRVOYANT] = Clairvoyant(horizon=args.horizon)
    if args.horizon > 1 and CLAIRVOYANT in policies:
        policies[f"{CLAIRVOYANT}-h{args.horizon}"] = policies.pop(CLAIRVOYANT)
    scene = {"data_dir": args.data_dir} if args.data_dir else {"scenario": args.scenario}
    try:
        results = sweep(policies, budgets=budgets, episodes=args.episodes, seed=args.seed, detector=args.detector,
                        max_cycles=args.frames, conditions=args.conditions, conventions=args.conventions,
                        **_channel_config(args), **scene)
    except PolicyMismatchError as error:
        raise SystemExit(f"coopenv evaluate: --policy: {error}") from None
    print(markdown_table(results))
    if args.csv:
        write_csv(results, args.csv)
    if args.plot:
        pareto_plot(results, args.plot)
    return 0


def _run_render(args) -> int:
    from coopenv.coop_perception import CoopPerceptionEnv
    from policies.sb3 import PolicyMismatchError
    from policies.video import VIDEO_SUFFIXES, episode_frames, write_video

    if not args.out.lower().endswith(VIDEO_SUFFIXES):
        raise SystemExit(f"coopenv render-episode: --out must end in {' or '.join(VIDEO_SUFFIXES)}, got {args.out!r}")
    if not args.fps > 0:
        raise SystemExit(f"coopenv render-episode: --fps must be positive, got {args.fps}")
    policy = _policy(args.policy)
    budget = int(args.budget) if args.budget.isdigit() else args.budget
    env = CoopPerceptionEnv(detector=args.detector, budget=budget, scenario=args.scenario, max_cycles=args.frames,
                            conditions=args.conditions, render_mode="rgb_array", **_channel_config(args))
    if hasattr(policy, "check_env"):
        try:
            policy.check_env(env)
        except PolicyMismatchError as error:
            raise SystemExit(f"coopenv render-episode: --policy: {error}") from None
    frames = episode_frames(env, policy, args.seed)
    print(f"Wrote {write_video(frames, args.out, args.fps)} ({len(frames)} frames, {args.policy}, seed {args.seed})")
    return 0


def _run_train(args) -> int:
    from pathlib import Path

    budgets = [int(b) if b.isdigit() else b for b in args.budget]
    config = {"detector": args.detector, "scenario": args.scenario, "max_cycles": args.frames, "cache": args.scenes,
              "episode_seeds": args.scenes, "conditions": args.conditions, **_channel_config(args)}
    variants = [{"budget": b} for b in budgets]
    path = Path(args.out) / "policy.pt"
    command = " ".join(["coopenv", *args.argv])
    if args.engine == "rllib":
        _train_rllib(args, config, variants, path, command)
    else:
        import torch

        from policies.pretrained import load_pretrained_policy
        from policies.sb3 import save_policy, train

        torch.set_num_threads(args.threads or 1)
        init = None
        if args.init is not None:
            try:
                init = load_pretrained_policy(args.init)
            except (ValueError, OSError) as error:
                raise SystemExit(f"coopenv train-policy: --init: {error}") from error
        if init is not None and args.imitate is not None:
            raise SystemExit("coopenv train-policy: give --init or --imitate, not both")
        imitate = make_policy(args.imitate) if args.imitate is not None else None
        n_envs = args.envs or max(len(budgets), 2)
        if (args.processes or 1) > n_envs:
            raise SystemExit(f"coopenv train-policy: --processes ({args.processes}) cannot exceed the environment "
                             f"copies ({n_envs}; --envs)")
        model = train("ppo", total_timesteps=args.timesteps, env_config=config,
                      n_envs=n_envs, env_configs=variants, seed=args.seed,
                      log_dir=args.out, checkpoint_every=max(args.timesteps // 10, 1000),
                      algo_kwargs={"n_steps": args.n_steps, "batch_size": 256, "gamma": args.gamma,
                                   "learning_rate": args.learning_rate, "ent_coef": args.ent_coef}, init=init,
                      processes=args.processes or 1, imitate=imitate)
        if imitate is not None:
            print(f"cloned {args.imitate}: the same action on {model.imitation_match:.1%} of its agent-steps")
        save_policy(model, path, config, name="ppo", command=command)
    print(f"saved {path}")
    return 0


def _train_rllib(args, config: dict, variants: list[dict], path, command: str) -> None:
    """``train-policy --engine rllib``: RLlib's PPO on Ray, saved as the SB3 engine saves its policy."""
    from coopenv.cluster import RayMissing
    from policies import rllib
    from policies.sb3 import save_weights

    runners = 1 if args.num_env_runners is None else args.num_env_runners
    copies = args.envs or -(-len(variants) // max(runners, 1))  # enough copies for one per budget
    try:
        state_dict = rllib.train(args.timesteps, config, variants, num_env_runners=runners, copies=copies,
                                 seed=args.seed, address=args.address, log_dir=args.out, n_steps=args.n_steps,
                                 batch_size=256, gamma=args.gamma, learning_rate=args.learning_rate,
                                 ent_coef=args.ent_coef)
    except (RayMissing, ValueError) as error:
        raise SystemExit(f"coopenv train-policy: {error}") from error
    save_weights(path, config, state_dict, rllib.NET_ARCH, name="ppo", engine="rllib", command=command)


def _check_engine(args, parser: argparse.ArgumentParser) -> None:
    """Options of one engine are refused with the other, rather than silently ignored."""
    if args.engine == "rllib":
        for option, value in (("--init", args.init), ("--imitate", args.imitate), ("--threads", args.threads),
                              ("--processes", args.processes)):
            if value is not None:
                parser.error(f"{option} is for the sb3 engine")
    if args.engine != "rllib":
        for option, value in (("--num-env-runners", args.num_env_runners), ("--address", args.address)):
            if value is not None:
                parser.error(f"{option} is for --engine rllib (RLlib on Ray); the sb3 engine runs on this machine "
                             "(--processes)")
    elif args.num_env_runners is not None and args.num_env_runners < 0:
        parser.error("--num-env-runners must be at least 0")


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="coopenv", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    commands = parser.add_subparsers(dest="command", required=True)
    _add_policy_commands(commands)
    scene_commands.add_commands(commands)
    args = parser.parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)
    for name in ("episodes", "frames", "timesteps", "envs", "scenes", "threads", "processes"):
        value = getattr(args, name, None)
        if value is not None and value < 1:
            parser.error(f"--{name} must be at least 1")
    if args.command == "train-policy":
        _check_engine(args, parser)
    handlers = {"demo": _run_demo, "evaluate": _run_evaluate, "render-episode": _run_render, "train-policy": _run_train}
    if args.command in handlers:
        return handlers[args.command](args)
    return scene_commands.run(args, parser)


if __name__ == "__main__":
    sys.exit(main())
