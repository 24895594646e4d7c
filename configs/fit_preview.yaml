# A quick look (about a minute): smaller texture, fewer steps.
texture:
  res: 512
  levels: 4
optim:
  steps: 300
