"""Shared test fixtures: deterministic torch, headless MuJoCo, one thread per process."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("OMP_NUM_THREADS", "1")
# The backend the user's commands get (auto: real rclpy where it is installed, as in .venv), kept
# before tests/comm pins its in-process probes to one backend: rollout tests run on this one.
os.environ.setdefault(
    "LASER_ROS_BACKEND_UNDER_TEST", os.environ.get("LASER_ROS_BACKEND", "") or "auto"
)

import pytest
import torch

torch.set_num_threads(1)


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)


# --------------------------------------------------------------------------- kinds of test
# Markers by module (docs/testing.md): `make test` runs what is not `slow`, `make test-all` all.
KINDS_BY_MODULE = {
    "ros": {
        "test_comm_processes",
        "test_ros_graph",
        "test_nodes",
        "test_pipeline",
        "test_fleet",
        "test_foxglove",
        "test_bag_crash",
        "test_process_kills",
        "test_observation_flood",
        "test_soak",
        "test_bridge_inputs",
        "test_recorder_disk_full",
        "test_lifecycle",
        "test_live_parameters",
        "test_policy_node_inputs",
        "test_recorder_inputs",
        "test_two_sources",
        "test_drop_accounting",
        "test_live_view_inputs",
        "test_example_nodes_inputs",
    },
    "build": {"test_kernels", "test_mkl_path", "test_colcon_package"},
    "ray": {"test_sweep"},
    "train": {
        "test_trainer",
        "test_training_faults",
        "test_package",
        "test_reach_avoid",
        "test_laser_distributions",
        "test_evaluate",
        "test_laser_variants",
        "test_from_bags",
    },
    "sim": {
        "test_simulation",
        "test_data_generate",
        "test_data_load",
        "test_camera",
        "test_evaluate",
    },
    "onnx": {"test_onnx_export"},
}

# The long tests of each area, left to `make test-all` so that `make test` stays a few minutes on
# two cores; each area keeps faster tests of the same code in `make test` (named beside).
SLOW_TESTS = {
    # a fresh C++ build of the fused kernels (minutes); the kernels' maths: the other test_kernels
    "test_kernels::test_a_stale_torch_build_lock_does_not_hang_the_next_load",
    # subprocesses that import torch and train; the MKL switch logic: the other test_mkl_path
    "test_mkl_path::test_matmuls_with_the_library_preloaded_compute_the_same_values",
    "test_mkl_path::test_a_training_process_on_amd_runs_with_the_library_unless_opted_out",
    # a second colcon build; the first is test_colcon_build_succeeds_without_fallbacks
    "test_colcon_package::test_symlink_install_build",
    "test_colcon_package::test_setup_sh_puts_the_install_tree_first_and_the_node_runs_from_it",
    # a private Ray instance running real runs; the sweep's planning and tables stay fast
    "test_sweep::test_sweep_on_ray_resumes_records_failures_and_skips_finished_runs",
    # trainer runs in subprocesses, every baseline, diagnose's rollouts; test_train_writes_...,
    # test_a_snapshot_resumes_exactly_like_its_run and the resume refusals stay
    "test_trainer::test_baselines_train_checkpoint_resume_and_evaluate",
    "test_trainer::test_resume_after_sigkill_matches_uninterrupted_run",
    "test_trainer::test_a_signal_stops_at_a_step_with_a_checkpoint_and_resume_is_exact",
    "test_trainer::test_critic_ranking_branches_candidates_from_the_policys_states",
    "test_trainer::test_diagnose_scores_the_very_rollouts_evaluate_runs",
    # adjoint matching trained to convergence on toys; the discretisation: test_laser_math
    "test_laser_distributions::test_adjoint_matching_matches_tilt_of_learned_base",
    "test_laser_distributions::test_adjoint_matching_against_true_uniform_ball_tilt",
    "test_laser_distributions::test_tilt_sharpens_as_alpha_falls",
    # the reach-avoid training of six methods; its environment and dataset tests stay
    "test_reach_avoid::test_figure_command_smoke",
    # every agent exported; the LASER export and the ONNX node stay
    "test_onnx_export::test_every_acting_kind_exports_and_matches_torch",
    # more multi-process rollouts with kills; the policy-node kill and restart stays
    "test_process_kills::test_bridge_sigkill_bag_keeps_every_finished_episode_new_bridge_is_answered_then_aborts_cleanly",
    "test_process_kills::test_recorder_keeps_chunks_sent_before_it_discovered_the_publisher_not_those_before_it_started",
    "test_pipeline::test_recorder_sigkill_loses_a_bounded_tail_and_recover_rewrites_it",
    "test_fleet::test_fleet_of_bridges_reproduces_each_robots_in_process_evaluation",
    "test_foxglove::test_rollout_with_foxglove_serves_the_bag_bytes_live",
    "test_camera::test_closed_loop_rollout_with_camera_makes_videos",
    # two generator workers over full episodes; the layout and the seeding stay
    "test_data_generate::test_workers_give_identical_bytes",
    # bf16 on a CPU without bf16 units is emulated (~20x slower); the fp32 cases stay
    "test_laser_distributions::test_base_flow_radial_cdf_is_uniform_ball[bf16-2]",
    "test_laser_distributions::test_base_flow_radial_cdf_is_uniform_ball[bf16-5]",
    "test_laser_distributions::test_decoder_reproduces_bimodal_actions[bf16]",
    # QAM's adjoint matching trained to convergence on a toy; QAM's exact-shift and switch
    # tests stay
    "test_qam_agent::test_adjoint_matching_on_the_action_flow_shifts_a_gaussian_by_tau_sigma_squared",
    # a real rollout recorded and converted; the converter's transition-by-transition tests on
    # bags of real MuJoCo steps stay
    "test_from_bags::test_round_trip_of_a_real_rollout_of_the_shipped_policy",
    # laser-rollout end to end; the rollout over DDS against the in-process evaluation stays
    "test_pipeline::test_rollout_command_runs_and_reports",
    # floods and kills: the DDS flood and the recorder and bridge input tests stay
    "test_observation_flood::test_flood_every_observation_is_answered_rejected_or_counted_dropped_rclpy",
    "test_process_kills::test_policy_node_sigkill_bridge_holds_and_a_restarted_node_continues_the_rollout",
    # full-length generated episodes; the scene keys and the seeding stay
    "test_data_generate::test_full_episode_layout_and_ogbench_load",
    "test_data_generate::test_episodes_run_with_kernels_pinned_to_avx2",
    # the bridge's live parameter and reset service over rclpy; the bridge's start-up checks and
    # the policy node's live parameters stay
    "test_bridge_inputs::test_action_timeout_is_live_and_read_only_parameters_are_refused",
    "test_bridge_inputs::test_reset_episode_service_ends_the_episode_and_starts_the_next",
    # more trainer runs; test_train_writes_logs_checkpoints_and_plot and the refusals stay
    "test_trainer::test_a_snapshot_resumes_exactly_like_its_run",
    "test_trainer::test_resume_refuses_another_dataset_file_by_its_content",
    "test_training_faults::test_resume_with_dangling_latest_is_an_error_and_changes_nothing",
    # our DDS backend and real rclpy in two processes; each backend's process tests stay
    "test_comm_processes::test_dds_backend_and_real_rclpy_interoperate",
    # two bags compared; single-bag analysis stays
    "test_analysis::test_compare_two_bags",
    # more node processes over rclpy: the lifecycle, the hot swap, the bad-parameter and the
    # two-source detection tests stay
    "test_live_parameters::test_read_only_parameters_are_refused_and_live_ones_take_effect",
    "test_live_parameters::test_fleet_node_changes_seed_and_deterministic_live_and_refuses_the_rest",
    "test_lifecycle::test_stray_ros_arguments_warn_and_help_exits_0",
    "test_recorder_inputs::test_recorder_parameters_are_read_only_and_a_set_is_refused",
    "test_policy_node_inputs::test_unavailable_device_is_blamed_on_the_device",
    "test_two_sources::test_one_policy_node_and_one_bridge_report_no_mixing",
    "test_ros_graph::test_incompatible_qos_reaches_our_node_as_a_qos_event",
    "test_nodes::test_checkpoint_that_does_not_fit_the_environment_is_refused",
    "test_nodes::test_bridge_realtime_mode_applies_one_action_per_tick",
    "test_nodes::test_policy_of_another_task_of_the_same_sizes_runs_with_one_warning",
    # more bag conversions; the transition-by-transition check and the merge stay
    "test_from_bags::test_other_env_stateless_and_mixed_bags_are_refused_with_one_line",
    "test_from_bags::test_a_reward_that_ogbench_would_not_give_is_reported",
    # more camera rollouts; the PNG frames test stays
    "test_camera::test_rendering_does_not_change_the_rollout",
    "test_camera::test_bridge_with_broken_gl_fails_at_start_up_in_one_line",
    "test_camera::test_last_state_of_an_episode_gets_a_frame",
    # the fleet's lifecycle; the single-robot node's, on the same shared lifecycle code, stays
    "test_lifecycle::test_managed_fleet_follows_the_lifecycle_transitions",
    # more trainer and evaluation runs
    "test_trainer::test_diagnose_compares_q_with_monte_carlo_and_counts_failure_modes",
    "test_trainer::test_keep_every_removes_the_resume_points_between_kept_checkpoints",
    "test_trainer::test_resume_drops_a_log_row_cut_short_by_a_kill",
    "test_policy_folder::test_eval_on_an_env_of_other_sizes_is_one_line",
}


def _module_and_name(item: pytest.Item) -> tuple[str, str]:
    """``tests/faults/test_soak.py::test_x[dds]`` -> ``("test_soak", "test_x")``."""
    module = item.nodeid.split("::", 1)[0].rsplit("/", 1)[-1].removesuffix(".py")
    return module, item.originalname if hasattr(item, "originalname") else item.name


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Mark every test with its kinds, and the long ones `slow`, by module and test name."""
    for item in items:
        module, name = _module_and_name(item)
        for kind, modules in KINDS_BY_MODULE.items():
            if module in modules:
                item.add_marker(getattr(pytest.mark, kind))
        if f"{module}::{name}" in SLOW_TESTS or f"{module}::{item.name}" in SLOW_TESTS:
            item.add_marker(pytest.mark.slow)
