# From Python: load the committed paper-example pair and run the adaptive loop (from the repo root).
import ccm_casadi as ccm

model = ccm.load_model("problems/cstr.py")
pair = ccm.TrainedPair.load("reports/paper_example", model)
controller = ccm.GeodesicController(model, pair.metric_function())
estimator = ccm.MovingHorizonEstimator(model, horizon=10)
reference = ccm.ReferenceGenerator(model, weights=[0.0, 1.0])  # hold x2, x1 follows
result = ccm.simulate(model, controller, estimator, reference, x0=[0.6, 0.01],
                      setpoints=[(0, [0.936, 0.2]), (6, [0.940, 0.3])],
                      true_parameter=[1.25, 1.375], steps=30,
                      initial_estimate=[2.50, 1.522], estimator_start=2)
error = abs(result.x[-1] - result.x_ref[-1]).max()
print(f"final error {error:.2e}, estimate {result.estimate[-1]}, faults {result.faults}")
