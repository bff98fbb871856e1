"""The paper's pipeline: the closed-loop runner and its trial specification (`runner`,
`runspec`), dataset generation (`generate`), closed-loop evaluation (`evaluate`), the paper
end to end (`reproduce`), its figures (`figures`) and the open-loop demo (`demo`)."""
