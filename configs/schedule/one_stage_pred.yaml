# Pool with the model's own predicted logits from step 0: the ScheduleConfig default stages (one
# stage `main`, pool_with predicted, act_loss_weight 1.0, aff_loss_weight 0.5).
name: one_stage_pred
