# kubectl apply -k deploy/k8s          (add  namespace: robots  here to place it in a namespace)
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - deployment.yaml
  - service.yaml
  - hpa.yaml
  - pdb.yaml
# No registry is assumed: push `make docker`'s image to yours and name it here.
images:
  - name: nerfgrad
    newName: nerfgrad
    newTag: latest
