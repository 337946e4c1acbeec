"""The torch side: behaviour models, training windows and training, the learned predictors, predict-eval."""
